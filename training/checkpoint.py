"""Checkpoints that load with ``torch.load(path, weights_only=True)``: tensors and plain Python only.

Contents: ``format``, ``config`` (``config.to_dict``), ``model``, ``optimizer``, ``scaler`` (or None),
``step``, ``epoch``, ``epoch_step`` (batches of the current epoch already consumed: the sampler
position), ``best`` (best validation score so far), ``rng`` ({"torch": ByteTensor, "cuda": [..]}).
Written to a temporary file beside the target and renamed, so an interrupted save never leaves a
half-written checkpoint.
"""

from __future__ import annotations

import pickle
import re
import zipfile
from pathlib import Path
from typing import Any

import torch

from datagen.layout import atomic_write_with
from polar6d.errors import Polar6dError

FORMAT = "polar6d-teacher-v1"
# model-config keys that change the architecture: a checkpoint with other values cannot be loaded
ARCH_KEYS = (
    "backbone",
    "stages",
    "input_size",
    "output_size",
    "modality",
    "use_normals",
    "num_classes",
    "stem_channels",
    "fused_channels",
    "decoder_channels",
    "norm",
    "pnp_channels",
    "pnp_fc",
    "pnp_masked",
    "pnp_box",
)


class CheckpointError(Polar6dError):
    """A checkpoint file that is missing, corrupt, or does not match the requested model."""


def save_checkpoint(path: str | Path, state: dict[str, Any]) -> None:
    """Atomically write ``state`` (plus the format tag) to ``path``."""
    state = {"format": FORMAT, **state}
    atomic_write_with(path, lambda tmp: torch.save(state, tmp), suffix=".tmp")


# pickle protocol 2, then torch's legacy-format magic number 0x1950a86a20f9469cfc6c as a LONG1
_LEGACY_MAGIC = b"\x80\x02\x8a\x0al\xfc\x9cF\xf9 j\xa8P\x19"


def load_weights_only(
    path: str | Path, what: str = "a polar6d checkpoint", map_location: str | torch.device = "cpu"
) -> Any:
    """``torch.load(path, weights_only=True)``; any failure is a one-line CheckpointError
    ``PATH: not WHAT (reason)`` — never torch's advice to retry with weights_only=False."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError("no such file", str(path))
    # torch.save writes a zip archive; torch < 1.6 wrote a pickle stream that opens with its magic number
    # (published ImageNet weights still come that way). Anything else (empty, a truncated zip: the central
    # directory is at the end, random bytes, another format) is refused before torch guesses at it.
    if not zipfile.is_zipfile(path):
        with open(path, "rb") as f:
            legacy = f.read(len(_LEGACY_MAGIC)) == _LEGACY_MAGIC
        if not legacy:
            raise CheckpointError(
                f"not {what} (not a torch file: empty, truncated, corrupt or another format)", str(path)
            )
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as e:
        raise CheckpointError(f"not {what} ({_weights_only_reason(e)})", str(path)) from None
    except RuntimeError as e:
        if "PytorchStreamReader" in str(e) or "inline_container" in str(e):
            reason = "a zip archive, but not one that torch.save wrote"  # e.g. an .npz
        else:
            reason = _first_line(e)
        raise CheckpointError(f"not {what} ({reason})", str(path)) from None
    except (EOFError, zipfile.BadZipFile, ValueError, OSError, KeyError, TypeError) as e:
        raise CheckpointError(f"not {what} ({_first_line(e)})", str(path)) from None


def read_pretrained_state_dict(path: Path) -> dict[str, torch.Tensor]:
    """A backbone's local weight file (``model.pretrained_path``): a dict of tensors, loaded weights-only;
    FileNotFoundError / CheckpointError naming the key and the file otherwise."""
    if not path.is_file():
        raise FileNotFoundError(f"model.pretrained_path: {path}: no such file")
    try:
        sd = load_weights_only(path, "a readable state_dict")
    except CheckpointError as e:
        raise CheckpointError(str(e), "model.pretrained_path") from None
    if not isinstance(sd, dict) or not all(isinstance(v, torch.Tensor) for v in sd.values()):
        raise CheckpointError(
            f"{path}: not a state_dict (expected a dict of tensors, got {type(sd).__name__})",
            "model.pretrained_path",
        )
    return sd


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Load with weights_only=True; any failure becomes a CheckpointError naming the file."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError("checkpoint not found", str(path))
    state = load_weights_only(path, "a polar6d checkpoint", map_location)
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        got = state.get("format") if isinstance(state, dict) else type(state).__name__
        raise CheckpointError(
            f"not a polar6d teacher checkpoint (format {got!r}, expected {FORMAT!r})", str(path)
        )
    for key in ("config", "model", "step"):
        if key not in state:
            raise CheckpointError(f"checkpoint lacks '{key}'", str(path))
    _check_config(path, state["config"])
    return state


def resume_from(run_dir: str | Path, resume: bool, load=None) -> dict[str, Any] | None:
    """The state to resume a run folder from: ``RUN/checkpoints/last.pt`` loaded (with ``load``,
    default ``load_checkpoint``) when ``resume``, else None. A CheckpointError when resuming a run
    that has no checkpoint, or starting afresh in one that has."""
    last = Path(run_dir) / "checkpoints" / "last.pt"
    if resume:
        if not last.is_file():
            raise CheckpointError(f"{last}: nothing to resume (no checkpoint in {run_dir})")
        return (load or load_checkpoint)(last)
    if last.is_file():
        raise CheckpointError(
            f"{last}: run directory already has a checkpoint; pass --resume or use a new --out"
        )
    return None


def _check_config(path: Path, config: Any) -> None:
    """The stored config must rebuild (``config.from_dict``): a damaged one is named here, with the
    file, instead of failing later as a TypeError deep inside the model code."""
    from .config import ConfigError, from_dict

    sections = config.items() if isinstance(config, dict) else ()
    if not isinstance(config, dict) or not all(isinstance(v, dict) for k, v in sections if k != "preset"):
        raise CheckpointError("checkpoint config is not a mapping of sections", str(path))
    try:
        from_dict(config)
    except ConfigError as e:
        raise CheckpointError(f"checkpoint config: {e}", str(path)) from None


_ANSI = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")


def _first_line(e: BaseException, limit: int = 160) -> str:
    """``Type: first line`` of an exception, without terminal colour codes, at most ``limit`` chars."""
    text = _ANSI.sub("", str(e)).strip()
    line = text.splitlines()[0].strip() if text else ""
    line = f"{type(e).__name__}: {line}" if line else type(e).__name__
    return line if len(line) <= limit else line[: limit - 3] + "..."


def _weights_only_reason(e: pickle.UnpicklingError) -> str:
    """A short reason for torch's weights-only refusal, without its advice to load with
    weights_only=False: that advice would run whatever code a malicious file carries."""
    text = _ANSI.sub("", str(e))
    glob = re.search(r"GLOBAL ([\w.]+)", text)
    if glob:
        return f"it pickles the Python object {glob.group(1)}, which could run code; refused unloaded"
    why = re.search(r"WeightsUnpickler error:\s*(.+)", text)
    if why:
        return f"not a weights-only pickle: {why.group(1).strip()}"
    if "Weights only load failed" in text:
        return "not a weights-only pickle"
    return _first_line(e)


# architecture keys added after checkpoints were first written: a file without one has this value
_ARCH_DEFAULTS = {"pnp_masked": False, "pnp_box": False}


def check_compatible(path: str | Path, ckpt_config: dict, config: dict) -> None:
    """Raise CheckpointError naming every architecture key (and the preset) that differs."""
    diffs = []
    if ckpt_config.get("preset") != config.get("preset"):
        diffs.append(
            f"preset: checkpoint {ckpt_config.get('preset')!r} vs requested {config.get('preset')!r}"
        )
    cm, m = ckpt_config.get("model", {}), config.get("model", {})
    for k in ARCH_KEYS:
        if cm.get(k, _ARCH_DEFAULTS.get(k)) != m.get(k, _ARCH_DEFAULTS.get(k)):
            diffs.append(f"model.{k}: checkpoint {cm.get(k)!r} vs requested {m.get(k)!r}")
    if diffs:
        raise CheckpointError("checkpoint does not match the requested model: " + "; ".join(diffs), str(path))


def rng_state() -> dict[str, Any]:
    """The global torch RNG states (CPU, and CUDA when initialised) as tensors."""
    state = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
