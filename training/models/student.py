"""The lightweight student of self-supervised fine-tuning: a direct pose regressor (no geometry decoder,
no Patch-PnP) on the teacher's modalities, with the teacher's pose outputs and targets (allocentric
rot6d + SITE, ``training.pose``), so both decode with the same ``decode_pose``.

    inputs --2x2 average pool--> pol (4 x RGB) + AoLP/DoLP --PolStem--+
                                 priors (3 x normal + valid) --stem---+ concat (one encoder, not two)
        -> [conv 3x3 s2, norm, ReLU] + [conv 3x3, norm, ReLU] per width -> flatten [+ box] -> PoseFC

The fusion stems run at half the ROI's resolution: at full resolution they alone cost about as much
as the rest of the student (measured, ``benchmarks/student.py``). The flatten (not a global pooling)
keeps where in the ROI the object is, which SITE's (dx, dy) need; with ``model.pnp_box`` the input box
(``roi_box_features``) joins the flattened features, as it does for the teacher's Patch-PnP.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from ..config import ModelConfig
from .heads import BOX_FEATURES, PoseFC, batch_box_features, conv_block
from .teacher import PolStem, PriorStem

_MAPS = ("rgb", "pol", "aolp", "dolp", "priors", "valid_in")


def _pool2(x: torch.Tensor) -> torch.Tensor:
    """2x2 average pooling over the last two dims. Shape: (..., R, R) -> (..., R/2, R/2)."""
    return F.avg_pool2d(x.flatten(0, -3)[:, None], 2)[:, 0].reshape(
        *x.shape[:-2], *(d // 2 for d in x.shape[-2:])
    )


class PoseStudent(nn.Module):
    """forward(inputs, coords2d, obj_index, extent_m) as ``PPPNet`` (coords2d and extent_m unused, kept so
    one training and prediction loop runs both) -> dict rot6d (B, 6), site (B, 3).

    Shape: inputs ``rgb`` (B, 3, R, R) | ``pol`` (B, 4, 3, R, R), ``aolp`` (B, 2, R, R), ``dolp``
    (B, 1, R, R) [+ ``priors`` (B, 9, R, R), ``valid_in`` (B, 1, R, R)] [+ with ``model.pnp_box``:
    ``box_xywh`` (B, 4), ``roi_center_px`` (B, 2), ``roi_size_px`` (B,)], obj_index (B,).
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        f = cfg.fused_channels
        if cfg.modality == "rgb":
            self.pol_stem, cin = None, 3
        else:
            self.pol_stem, cin = PolStem(cfg.stem_channels, f, cfg.norm), f
        if cfg.modality == "polrgb+phyn":
            self.prior_stem = PriorStem(cfg.stem_channels, f, cfg.norm)
            cin += f
        else:
            self.prior_stem = None
        layers = []
        for width in cfg.student_channels:
            layers += [conv_block(cin, width, cfg.norm, stride=2), conv_block(width, width, cfg.norm)]
            cin = width
        self.encoder = nn.Sequential(*layers)
        side = cfg.input_size // 2 ** (1 + len(cfg.student_channels))
        nbox = BOX_FEATURES if cfg.pnp_box else 0
        self.head = PoseFC(cin * side * side, tuple(cfg.pnp_fc), cfg.num_classes, nbox)

    def set_site_mean(self, mean: torch.Tensor) -> None:
        self.head.set_site_mean(mean)

    def forward(
        self,
        inputs: dict[str, torch.Tensor],
        coords2d: torch.Tensor,
        obj_index: torch.Tensor,
        extent_m: torch.Tensor,
    ) -> dict[str, torch.Tensor]:
        half = {k: _pool2(v) for k, v in inputs.items() if k in _MAPS}
        if self.pol_stem is None:
            x = half["rgb"]
        else:
            x = self.pol_stem(half["pol"], half["aolp"], half["dolp"])
        if self.prior_stem is not None:
            # priors are 0 off-object (assemble_inputs), so a 2x2 cell that is partly off-object pools
            # to a shortened prior; its pooled validity (the covered fraction) goes with it
            x = torch.cat([x, self.prior_stem(half["priors"], half["valid_in"])], 1)
        # the box gives the object's extent (SITE's depth) to a fraction of a pixel
        box = batch_box_features(inputs) if self.cfg.pnp_box else None
        rot6d, site = self.head(self.encoder(x), obj_index, box)
        return {"rot6d": rot6d, "site": site}
