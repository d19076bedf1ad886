"""Patch-PnP refit: a fresh pose head trained alone on the frozen network's maps (``pretrain``'s last stage).

Why (``benchmarks/teacher_probe.py`` on the ``cpu-small`` protocol's teacher): the jointly trained
head sees each map only a few times (1500 steps x 8 crops) while the maps themselves still move,
and it reads the NOCS / normal maps' background, which no loss supervises. A head trained for
3000 x 32 crops on the frozen maps doubled the test rotation recall (``ad_gt_t`` 18.7 -> 34.8 %), and
multiplying the maps by the predicted mask (appended as a channel, ``model.pnp_masked``) gave 41.3 %.

The stage caches, once, the network's outputs for ``draws`` DZI draws of every training crop (no
colour augmentation) with the pose targets the losses read, then trains a new ``PatchPnP`` (the
model's sizes, SITE offsets and pose-loss weights) on them with Adam and a cosine schedule. Only the
cache's forward passes touch the network, so the stage costs about one epoch of inference plus
``steps`` head updates.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

import torch

from .config import LossConfig, ModelConfig
from .input_cache import assembled_batches
from .losses import supervised_losses, total_loss
from .models.heads import PatchPnP
from .models.teacher import pnp_input

__all__ = ["CACHE_FIELDS", "REFIT_MODEL_POINTS", "cache_maps", "head_inputs", "new_head", "HeadRefit"]

# model points per crop for L_R in the refit: the point-matching loss over every symmetry (36 about a
# continuous axis) is most of a refit step's cost, 3 steps/s with the schedule's 3000 points on 2
# cores; teacher_probe measured the refit's gains with 500
REFIT_MODEL_POINTS = 500

# batch fields the pose losses, decoding and scoring read, cached beside the network's outputs
CACHE_FIELDS = (
    "coords2d", "obj_index", "obj_id", "extent_m", "model_points_m", "sym_R", "sym_count", "K",
    "roi_center_px", "roi_size_px", "diameter_m", "R_cam_obj", "t_cam_obj_m", "rot6d_allo", "site",
    "nocs", "normals", "mask_visib", "image_wh", "box_xywh",
)  # fmt: skip


@torch.no_grad()
def cache_maps(
    model: torch.nn.Module,
    dataset,
    modality: str,
    batch: int = 32,
    epochs: Iterable[int] = (0,),
    device: torch.device | None = None,
    on_batch: Callable[[int], None] | None = None,
) -> dict[str, torch.Tensor]:
    """The model's outputs and the targets of every sample of ``dataset`` for each of ``epochs`` (its
    random draws: DZI on a training dataset), on the CPU.

    Shape: -> {field: (N, ...)} with p_nocs, [p_normals] (N, 3, O, O) (the latter with a normals head),
    p_mask (N, 1, O, O), p_rot6d (N, 6), p_site (N, 3) beside ``CACHE_FIELDS``.
    """
    model.eval()
    device = device or torch.device("cpu")
    parts = []
    for raw, b in assembled_batches(dataset, modality, epochs, batch, device):
        o = model(b, b["coords2d"], b["obj_index"], b["extent_m"])
        rec = {k: raw[k] for k in CACHE_FIELDS}
        rec |= {"p_nocs": o["nocs"].float().cpu(), "p_mask": o["mask"].float().cpu()}
        rec |= {"p_rot6d": o["rot6d"].float().cpu(), "p_site": o["site"].float().cpu()}
        if "normals" in o:
            rec["p_normals"] = o["normals"].float().cpu()
        parts.append(rec)
        if on_batch is not None:
            on_batch(len(raw["obj_id"]))
    return {k: torch.cat([p[k] for p in parts]) for k in parts[0]}


def head_inputs(maps: dict, kind: str, use_normals: bool = True) -> torch.Tensor:
    """Patch-PnP's input from cached maps: ``pred`` (as the network feeds it), ``pred_masked`` (times the
    predicted mask, mask appended) or ``gt`` (GT NOCS, normals and visible mask, masked).

    Shape: -> (N, 5 [+ 3] [+ 1], O, O).
    """
    if kind == "gt":
        normals = maps["normals"] if use_normals else None
        return pnp_input(maps["nocs"], maps["extent_m"], maps["coords2d"], normals, maps["mask_visib"])
    normals = maps["p_normals"] if use_normals else None
    mask = maps["p_mask"] if kind == "pred_masked" else None
    return pnp_input(maps["p_nocs"], maps["extent_m"], maps["coords2d"], normals, mask)


def new_head(
    m: ModelConfig, in_channels: int, site_mean: torch.Tensor, seed: int, box_features: int = 0
) -> PatchPnP:
    """A freshly initialised Patch-PnP of the model's sizes with its SITE offsets (seeded, the global RNG
    untouched)."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        pnp = PatchPnP(
            in_channels, m.output_size, m.pnp_channels, tuple(m.pnp_fc), m.num_classes, box_features
        )
    pnp.set_site_mean(site_mean.detach().clone())
    return pnp


class HeadRefit:
    """Train ``head`` on ``x`` (the cached head inputs) [and ``box``, its box features] against the
    cached pose targets.

    Adam at ``lr`` with a cosine schedule over ``steps``; each step draws ``batch`` crops with
    replacement from a seeded generator, so ``state_dict`` / ``load_state_dict`` resume exactly.
    """

    def __init__(
        self, head: PatchPnP, x: torch.Tensor, maps: dict, loss_cfg: LossConfig, steps: int, batch: int,
        lr: float, seed: int, box: torch.Tensor | None = None,
    ):  # fmt: skip
        self.head, self.x, self.box, self.maps, self.loss_cfg = head, x, box, maps, loss_cfg
        self.steps, self.batch, self.step = int(steps), int(batch), 0
        self.opt = torch.optim.Adam(head.parameters(), lr=lr)
        self.sched = torch.optim.lr_scheduler.CosineAnnealingLR(self.opt, max(1, self.steps))
        self.gen = torch.Generator().manual_seed(int(seed))

    def train_step(self) -> dict[str, float]:
        """One optimiser step; returns the weighted loss and its pose terms (means)."""
        self.head.train()
        idx = torch.randint(0, self.x.shape[0], (self.batch,), generator=self.gen)
        b = {k: v[idx] for k, v in self.maps.items()}
        rot6d, site = self.head(self.x[idx], b["obj_index"], None if self.box is None else self.box[idx])
        terms = supervised_losses({"rot6d": rot6d, "site": site}, b, use_normals=False)
        loss, means = total_loss(terms, self.loss_cfg)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        self.sched.step()
        self.step += 1
        return {"loss": float(loss.detach()), **{k: float(v.detach()) for k, v in means.items()}}

    def state_dict(self) -> dict:
        return {
            "head": self.head.state_dict(),
            "optimizer": self.opt.state_dict(),
            "scheduler": self.sched.state_dict(),
            "step": self.step,
            "generator": self.gen.get_state(),
        }

    def load_state_dict(self, s: dict) -> None:
        self.head.load_state_dict(s["head"])
        self.opt.load_state_dict(s["optimizer"])
        self.sched.load_state_dict(s["scheduler"])
        self.step = int(s["step"])
        self.gen.set_state(s["generator"])
