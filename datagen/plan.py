"""Which frames a ``generate`` run renders: the config's plan, the output folder's check and resume.

A frame is done when its record exists and every file it lists verifies (sha256); any other frame
is rendered (again). Nothing here writes, except ``remove_temp_files`` and ``FramePlan.drop_stale``,
which the runner calls only once the request is known to be good.
Hidden files owned here: ``RUN_STATE`` at the dataset root.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from . import layout
from .options import GenerateError
from .writer import STATUS_OK, Frame, load_record, record_path, verify_record

RUN_STATE = ".polar6d-generate.json"


@dataclass(frozen=True)
class FramePlan:
    planned: list[Frame]  # every frame of the config, in plan order
    selected: list[Frame]  # the first ``frames`` of them, asked for this run
    todo: list[Frame]  # selected frames without a verified record
    stale: list[Path]  # records of todo frames whose files are missing or corrupt
    n_resumed: int  # selected frames kept from earlier runs
    n_failed_kept: int  # of those, frames whose record says they failed (not redone by this run)

    def scene_dirs(self, root: Path) -> list[Path]:
        """The scene folders of the selected frames (where interrupted writes may have left temporaries)."""
        return sorted({layout.scene_dir(root, s, sc) for s, sc, _ in self.selected})

    def drop_stale(self) -> None:
        """Delete the stale records: their frames are redone, and a record means a complete frame."""
        for p in self.stale:
            p.unlink()


def plan_run(cfg, root: Path, config_hash: str, frames: int | None) -> FramePlan:
    """Check ``root`` (see ``check_out_dir``) and split the config's plan into kept and to-do frames.

    Read-only: the records' files are verified but nothing is changed.
    """
    from .sampling import plan_frames

    planned = [(str(s), int(sc), int(im)) for s, sc, im in plan_frames(cfg)]
    selected = planned if frames is None else planned[:frames]
    resuming = check_out_dir(root, config_hash)
    todo, stale, n_resumed, n_failed_kept = [], [], 0, 0
    for frame in selected:
        rec = load_record(root, *frame) if resuming else None
        if rec is not None and not verify_record(root, rec):
            n_resumed += 1
            n_failed_kept += rec["status"] != STATUS_OK
            continue
        if rec is not None:
            stale.append(record_path(root, *frame))
        todo.append(frame)
    return FramePlan(planned, selected, todo, stale, n_resumed, n_failed_kept)


def check_out_dir(root: Path, config_hash: str) -> bool:
    """Raise if ``root`` holds something else; return True if it already holds this config's dataset."""
    if root.exists() and not root.is_dir():
        raise GenerateError("output path exists and is not a folder", str(root))
    if not root.exists() or not any(root.iterdir()):
        return False
    for name in (RUN_STATE, layout.MANIFEST):
        p = root / name
        if p.is_file():
            try:
                other = layout.read_json(p).get("config_hash")
            except (ValueError, AttributeError) as e:
                reason = f"unreadable ({e}); remove the folder or choose another --out"
                raise GenerateError(reason, str(p)) from e
            if other != config_hash:
                raise GenerateError(
                    f"holds a dataset of config hash {other}, this config's hash is {config_hash}; "
                    "choose another --out",
                    str(root),
                )
            return True
    raise GenerateError("folder is not empty and holds no polar6d dataset; choose another --out", str(root))


def remove_temp_files(dirs: Iterable[Path]) -> int:
    """Remove leftovers of interrupted atomic writes (``.{name}.XXXXXXXX{suffix}``) under ``dirs``."""
    n = 0
    for d in dirs:
        if not d.is_dir():
            continue
        for dirpath, _, names in os.walk(d):
            for name in names:
                if name.startswith(".") and name != RUN_STATE and name.count(".") >= 2:
                    os.unlink(os.path.join(dirpath, name))
                    n += 1
    return n
