"""Training inputs held in memory: ``draws`` epochs of a training ``PoseDataset``, assembled once.

Why: on two CPU cores the data pipeline, not the network, bounds a small model's training.
Measured per crop for ``student-cpu`` (1 thread): reading the frame, the DZI crop and the
augmentation 31–35 ms, assembling the inputs (priors included) 2.5 ms, the student's forward 1.8 ms,
L_R and the backward 11.8 ms with 3000 model points (3.2 ms with 500). Uncached it trained at ~18
crops/s and its rotation loss stayed flat at ~0.68; cached (4 draws, 500 model points) the same
student trains at ~150 crops/s on one thread.

Draw ``k`` is the dataset's epoch ``k``: its DZI boxes and colour augmentation, exactly what the
uncached loader would give in that epoch. Epoch ``e`` of training reads draw ``e mod draws``, so
the augmentation repeats after ``draws`` epochs. The maps (``pol``, ``rgb``, ``aolp``, ``dolp``,
``priors``, ``valid_in``) are stored in float16 and returned as float32; ``stokes`` (what they were
assembled from) is dropped. At a 64 px ROI with priors a crop and draw take ~0.25 MB.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator

import torch
from torch.utils.data import Dataset

from .data import collate
from .modalities import assemble_inputs

__all__ = ["CachedDraws", "INPUT_MAPS", "assembled_batches"]

# the assembled network inputs (``assemble_inputs``), stored in half precision
INPUT_MAPS = ("pol", "rgb", "aolp", "dolp", "priors", "valid_in")


def assembled_batches(
    dataset, modality: str, epochs: Iterable[int], batch: int, device: torch.device | str = "cpu"
) -> Iterator[tuple[dict, dict]]:
    """Every sample of ``dataset`` for each of ``epochs`` (its random draws), in order, in batches of
    ``batch``: (the collated batch, its ``assemble_inputs`` on ``device``)."""
    for epoch in epochs:
        dataset.set_epoch(epoch)
        for i in range(0, len(dataset), batch):
            raw = collate([dataset[j] for j in range(i, min(i + batch, len(dataset)))])
            yield raw, assemble_inputs(raw, modality, device)


class CachedDraws(Dataset):
    """``draws`` epochs of ``dataset`` with their inputs assembled for ``modality``, in memory (CPU).

    Behaves as the dataset does for ``build_loader``: ``set_epoch(e)`` selects draw ``e mod draws``
    and item ``i`` is sample ``i`` of that draw, already assembled (collate, then ``to_batch``).

    Shape: item -> the sample's fields without ``stokes``, plus pol (4, 3, R, R), rgb (3, R, R),
    aolp (2, R, R), dolp (1, R, R) [, priors (9, R, R)], valid_in (1, R, R), float32.
    """

    def __init__(
        self,
        dataset,
        modality: str,
        draws: int,
        batch: int = 32,
        on_batch: Callable[[int], None] | None = None,
    ):
        if draws < 1:
            raise ValueError(f"draws: expected >= 1, got {draws}")
        self.draws, self.draw = int(draws), 0
        chunks = []
        for raw, b in assembled_batches(dataset, modality, range(self.draws), batch):
            chunks.append({k: (v.half() if k in INPUT_MAPS else v) for k, v in b.items() if k != "stokes"})
            if on_batch is not None:
                on_batch(len(raw["obj_id"]))
        # (draws * N, ...) in draw order -> (draws, N, ...)
        self.fields = {k: torch.cat([c[k] for c in chunks]).unflatten(0, (self.draws, -1)) for k in chunks[0]}

    def set_epoch(self, epoch: int) -> None:
        self.draw = int(epoch) % self.draws

    def __len__(self) -> int:
        return self.fields["obj_id"].shape[1]

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        return {k: v[self.draw, i] for k, v in self.fields.items()}

    @staticmethod
    def to_batch(raw: dict, device: torch.device) -> dict:
        """A collated batch of cached items -> the network's batch on ``device`` (maps as float32)."""
        return {k: (v.to(device).float() if k in INPUT_MAPS else v.to(device)) for k, v in raw.items()}
