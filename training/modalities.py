"""Network inputs from a cropped linear Stokes image, vectorised over the batch on the training device.

The data loader delivers only the cropped Stokes ``stokes`` (B, 3, C, R, R), the crop intrinsics
``K_crop`` and the object's ``prior_eta``; everything the network sees is derived here, after
resampling, with the physics of ``polarimetry`` (AoLP / DoLP are never resampled). No ground truth
enters: the inputs of a test crop are what a camera and a detector give.

Normalisation: one gain per sample (1 / the mean grey S0 over the crop's lit pixels) on all Stokes
components, so all four polariser images scale together and AoLP, DoLP and the priors are unchanged.
It makes the inputs independent of exposure, and so undoes any global brightness gain exactly: the
training augmentation (``training.augment``) uses only changes that survive it.
"""

from __future__ import annotations

import torch

from polarimetry import aolp, dolp, intensities_from_stokes, normal_priors

__all__ = ["MODALITIES", "CHANNELS", "ANGLES_DEG", "assemble_inputs", "input_channels"]

ANGLES_DEG = (0.0, 45.0, 90.0, 135.0)

# modality -> the Batch-dict input fields the network reads (all are produced by assemble_inputs)
MODALITIES: dict[str, tuple[str, ...]] = {
    "rgb": ("rgb",),
    "polrgb": ("pol", "aolp", "dolp"),
    "polrgb+phyn": ("pol", "aolp", "dolp", "priors"),
}
# channels per field, flattened over the leading axes ("pol" is (4, 3) = 12 channels)
CHANNELS: dict[str, int] = {"rgb": 3, "pol": 12, "aolp": 2, "dolp": 1, "priors": 9, "valid_in": 1}


def input_channels(modality: str) -> dict[str, int]:
    """{field: channels} of a modality's input fields."""
    if modality not in MODALITIES:
        raise ValueError(f"modality: '{modality}' unknown, expected one of {sorted(MODALITIES)}")
    return {k: CHANNELS[k] for k in MODALITIES[modality]}


def assemble_inputs(
    batch: dict,
    modality: str,
    device: torch.device | str | None = None,
    *,
    with_priors: bool | None = None,
    eps: float = 1e-6,
) -> dict:
    """Add the network inputs ``pol rgb aolp dolp [priors] valid_in`` to a collated batch.

    Args:
        batch: needs ``stokes`` (B, 3, C, R, R) linear Stokes crop (C = 3 colours, or 1 for a mono
            camera, then replicated), ``K_crop`` (B, 3, 3) at input resolution, ``prior_eta`` (B,).
        modality: a key of ``MODALITIES``.
        device: where to compute (the training device); tensors already there are not copied.
        with_priors: compute ``priors`` (default: iff the modality uses them; they cost the most).
        eps: relative S0 (after normalisation) below which a pixel has no signal.

    Returns:
        a new dict: the batch's fields (moved to ``device``) plus the inputs, float32:
        pol (B, 4, 3, R, R), rgb (B, 3, R, R), aolp (B, 2, R, R) = (cos 2phi, sin 2phi),
        dolp (B, 1, R, R), priors (B, 9, R, R) = (n_d, n_s1, n_s2) xyz channels-first,
        valid_in (B, 1, R, R) float {0, 1}; aolp, dolp and priors are 0 where valid_in is 0.

    Shape:
        see Returns; the grey Stokes used for AoLP / DoLP / priors is the colour mean.
    """
    fields = input_channels(modality)
    need_priors = ("priors" in fields) if with_priors is None else bool(with_priors)
    dev = torch.device(device) if device is not None else batch["stokes"].device
    out = {k: (v.to(dev, non_blocking=True) if isinstance(v, torch.Tensor) else v) for k, v in batch.items()}
    S = out["stokes"].to(torch.float32)
    if S.ndim != 5 or S.shape[1] != 3 or S.shape[2] not in (1, 3) or S.shape[3] != S.shape[4]:
        raise ValueError(f"stokes: expected (B, 3, C in {{1, 3}}, R, R), got {tuple(S.shape)}")
    B = S.shape[0]
    if S.shape[2] == 1:
        S = S.expand(-1, -1, 3, -1, -1)
    s0_grey = S[:, 0].mean(1)  # (B, R, R)
    lit = s0_grey > 0
    mean_lit = (s0_grey * lit).flatten(1).sum(1) / lit.flatten(1).sum(1).clamp_min(1)
    gain = 1.0 / mean_lit.clamp_min(1e-12)
    S = S * gain.view(B, 1, 1, 1, 1)
    out["norm_gain"] = gain

    out["pol"] = intensities_from_stokes(S, ANGLES_DEG, axis=1)  # (B, 4, 3, R, R)
    out["rgb"] = S[:, 0]
    S_grey = S.mean(2)  # (B, 3, R, R)
    rho, valid = dolp(S_grey, axis=1, eps=eps, return_valid=True)
    phi = aolp(S_grey, axis=1)
    vf = valid.to(S.dtype)
    out["aolp"] = torch.stack([torch.cos(2 * phi), torch.sin(2 * phi)], 1) * vf[:, None]
    out["dolp"] = (rho * vf)[:, None]
    if need_priors:
        eta = torch.as_tensor(out["prior_eta"], dtype=S.dtype, device=dev).view(B, 1, 1)
        K = torch.as_tensor(out["K_crop"], device=dev).to(S.dtype)
        n_d, n_s1, n_s2, ok = normal_priors(S_grey, eta, K=K, axis=1, eps=eps, return_valid=True)
        pri = torch.cat([n_d, n_s1, n_s2], dim=-1).permute(0, 3, 1, 2)  # (B, 9, R, R)
        valid = valid & ok
        vf = valid.to(S.dtype)
        out["priors"] = pri * vf[:, None]
    out["valid_in"] = vf[:, None]
    return out


def random_inputs(modality: str, batch: int, input_res: int, output_res: int, seed: int = 0) -> dict:
    """Random network inputs of the shapes ``assemble_inputs`` gives (plus ``coords2d``, ``obj_index``,
    ``extent_m`` and the input box a ``model.pnp_box`` head reads) for timing a network: a forward pass
    costs the same whatever the values.

    Shape: pol (B, 4, 3, R, R), rgb (B, 3, R, R), aolp (B, 2, R, R), dolp (B, 1, R, R), priors
    (B, 9, R, R) (``polrgb+phyn`` only), valid_in (B, 1, R, R), coords2d (B, 2, O, O), obj_index (B,),
    extent_m (B, 3), box_xywh (B, 4), roi_center_px (B, 2), roi_size_px (B,).
    """
    if modality not in MODALITIES:
        raise ValueError(f"modality: '{modality}' unknown, expected one of {sorted(MODALITIES)}")
    R, O, g = input_res, output_res, torch.Generator().manual_seed(seed)
    x = {
        "rgb": torch.rand(batch, 3, R, R, generator=g),
        "pol": torch.rand(batch, 4, 3, R, R, generator=g),
        "aolp": torch.rand(batch, 2, R, R, generator=g) * 2 - 1,
        "dolp": torch.rand(batch, 1, R, R, generator=g),
        "valid_in": torch.ones(batch, 1, R, R),
        "coords2d": torch.rand(batch, 2, O, O, generator=g),
        "obj_index": torch.zeros(batch, dtype=torch.long),
        "extent_m": torch.full((batch, 3), 0.1),
        "box_xywh": torch.tensor([[100.0, 80.0, 40.0, 30.0]]).expand(batch, 4),
        "roi_center_px": torch.tensor([[120.0, 95.0]]).expand(batch, 2),
        "roi_size_px": torch.full((batch,), 60.0),
    }
    if "priors" in input_channels(modality):
        x["priors"] = torch.rand(batch, 9, R, R, generator=g) * 2 - 1
    return x
