"""Decoder (skip-connected upsampling -> mask, NOCS, normals) and the Patch-PnP pose head.

Class awareness: every head has ``num_classes`` groups of output channels and ``select_class`` keeps
the group of each sample's ``obj_index`` (GDR-Net's class-aware heads). A class embedding would share
more, but per-class channels keep one-object training identical to PPP-Net's one-model-per-object
setup and cost only a few output channels.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from ..config import groups_for


def norm2d(kind: str, c: int) -> nn.Module:
    """BatchNorm2d or GroupNorm (group count from ``config.groups_for``)."""
    return nn.BatchNorm2d(c) if kind == "batch" else nn.GroupNorm(groups_for(c), c)


def conv_block(cin: int, cout: int, norm: str, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride, 1, bias=False), norm2d(norm, cout), nn.ReLU(inplace=True)
    )


def select_class(x: torch.Tensor, obj_index: torch.Tensor, per_class: int) -> torch.Tensor:
    """Keep each sample's class group of channels.

    Shape: x (B, C*per_class, ...), obj_index (B,) -> (B, per_class, ...).
    """
    B = x.shape[0]
    x = x.reshape(B, -1, per_class, *x.shape[2:])
    return x[torch.arange(B, device=x.device), obj_index.long()]


class Decoder(nn.Module):
    """Upsample the deepest feature x2 per level, concatenating each encoder skip, down to stride 4.

    Shape: feats list of (B, C_i, R/2**(i+2), R/2**(i+2)), shallow first -> (B, decoder_channels, R/4, R/4).
    """

    def __init__(self, in_channels: list[int], channels: int, norm: str):
        super().__init__()
        self.bottom = conv_block(in_channels[-1], channels, norm)
        self.ups = nn.ModuleList(
            nn.Sequential(conv_block(channels + c, channels, norm), conv_block(channels, channels, norm))
            for c in reversed(in_channels[:-1])
        )

    def forward(self, feats: list[torch.Tensor]) -> torch.Tensor:
        x = self.bottom(feats[-1])
        for up, skip in zip(self.ups, reversed(feats[:-1]), strict=True):
            x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
            x = up(torch.cat([x, skip], 1))
        return x


class GeometryHead(nn.Module):
    """Decoder features -> mask logits (1), NOCS in [0, 1] (3), unit normals (3, optional), per class.

    Shape: x (B, C, O, O), obj_index (B,) -> dict mask_logit (B,1,O,O), mask (B,1,O,O), nocs (B,3,O,O)
    [, normals (B,3,O,O)].
    """

    def __init__(self, channels: int, num_classes: int, use_normals: bool, norm: str):
        super().__init__()
        self.per_class = 1 + 3 + (3 if use_normals else 0)
        self.use_normals = use_normals
        self.conv = conv_block(channels, channels, norm)
        self.out = nn.Conv2d(channels, num_classes * self.per_class, 1)

    def forward(self, x: torch.Tensor, obj_index: torch.Tensor) -> dict[str, torch.Tensor]:
        y = select_class(self.out(self.conv(x)), obj_index, self.per_class)
        out = {"mask_logit": y[:, :1], "mask": torch.sigmoid(y[:, :1]), "nocs": torch.sigmoid(y[:, 1:4])}
        if self.use_normals:
            # eps keeps the direction of near-zero outputs defined instead of dividing by zero
            out["normals"] = F.normalize(y[:, 4:7].float(), dim=1, eps=1e-6).to(y.dtype)
        return out


def _fc_stack(cin: int, fc: tuple[int, int]) -> nn.Sequential:
    return nn.Sequential(
        nn.Flatten(),
        nn.Linear(cin, fc[0]),
        nn.LeakyReLU(0.1, inplace=True),
        nn.Linear(fc[0], fc[1]),
        nn.LeakyReLU(0.1, inplace=True),
    )


class PoseFC(nn.Module):
    """Flattened features -> allocentric rot6d + SITE (dx, dy, z), per class: a rotation and a
    translation branch of two FC layers each, then per-class outputs.

    SITE's output is ``site_mean`` (per class, a buffer: the training set's mean target, set by the
    trainer with ``set_site_mean`` and saved in the checkpoint) plus ``fc_site``'s, i.e. fc_site's bias
    starts at the mean (with Adam the same steps as initialising the bias there), so L_z starts at the
    target's spread instead of its magnitude.
    With ``box_features`` the features are concatenated with ``box`` (B, box_features), e.g.
    ``roi_box_features``, before the FC layers.
    Shape: h (B, ...) with ``in_features`` elements per sample, obj_index (B,) [, box (B, box_features)]
    -> rot6d (B, 6), site (B, 3).
    """

    def __init__(self, in_features: int, fc: tuple[int, int], num_classes: int, box_features: int = 0):
        super().__init__()
        self.rot_fc = _fc_stack(in_features + box_features, fc)
        self.site_fc = _fc_stack(in_features + box_features, fc)
        self.num_classes = num_classes
        self.box_features = box_features
        self.fc_rot = nn.Linear(fc[1], 6 * num_classes)
        self.fc_site = nn.Linear(fc[1], 3 * num_classes)
        self.register_buffer("site_mean", torch.zeros(num_classes, 3))

    def set_site_mean(self, mean: torch.Tensor) -> None:
        """Set the per-class SITE offset. Shape: (num_classes, 3)."""
        mean = torch.as_tensor(mean, dtype=self.site_mean.dtype)
        if mean.shape != self.site_mean.shape or not torch.isfinite(mean).all():
            raise ValueError(
                f"site_mean: expected finite {tuple(self.site_mean.shape)}, got {tuple(mean.shape)}"
            )
        self.site_mean.copy_(mean)

    def regress(
        self, h: torch.Tensor, obj_index: torch.Tensor, box: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        h = h.flatten(1)
        if self.box_features:
            if box is None or box.shape[-1] != self.box_features:
                got = None if box is None else tuple(box.shape)
                name = type(self).__name__
                raise ValueError(f"{name} reads {self.box_features} box features per crop, got {got}")
            h = torch.cat([h, box.to(h.dtype)], 1)
        rot6d = select_class(self.fc_rot(self.rot_fc(h)), obj_index, 6)
        site = select_class(self.fc_site(self.site_fc(h)), obj_index, 3)
        return rot6d, site + self.site_mean[obj_index.long()].to(site.dtype)

    def forward(
        self, h: torch.Tensor, obj_index: torch.Tensor, box: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        return self.regress(h, obj_index, box)


class PatchPnP(PoseFC):
    """GDR-Net's learnable PnP: geometry maps -> allocentric rot6d + SITE (dx, dy, z).

    3 x [conv 3x3 stride 2, GroupNorm, ReLU] (shared) -> flatten -> ``PoseFC``. GDR-Net shares the FC
    layers too; here translation has FC layers of its own and only the convolutions are shared.
    Measured on ground-truth maps of the teapot (1600 steps, batch 8, mean of 6 seeds; held-out
    ADD(-S) with the GT translation / ADD(-S) / median translation error): shared FCs 46 % / 20 % /
    18.8 mm, separate FCs 47 % / 22 % / 16.1 mm, two separate heads 33 % / 20 % / 13.0 mm (the
    rotation then gets no help from the translation terms).
    With ``box_features`` the flattened conv features are concatenated with ``box`` (``PoseFC``).
    Shape: x (B, C_in, O, O), obj_index (B,) [, box (B, box_features)] -> rot6d (B, 6), site (B, 3).
    """

    def __init__(
        self, in_channels: int, out_size: int, channels: int, fc: tuple[int, int], num_classes: int,
        box_features: int = 0,
    ):  # fmt: skip
        # the convs are built (and so drawn from the RNG) before the FC layers, as they always were:
        # the same seed gives the same initial weights
        layers, c = [], in_channels
        for _ in range(3):
            layers += [
                nn.Conv2d(c, channels, 3, 2, 1, bias=False),
                nn.GroupNorm(groups_for(channels), channels),
            ]
            layers += [nn.ReLU(inplace=True)]
            c = channels
        side = out_size
        for _ in range(3):
            side = (side + 1) // 2
        super().__init__(channels * side * side, fc, num_classes, box_features)
        self.convs = nn.Sequential(*layers)

    @property
    def trunk(self) -> nn.Module:
        """The last module whose output rotation and SITE share (for gradient-norm measurements)."""
        return self.convs

    def forward(
        self, x: torch.Tensor, obj_index: torch.Tensor, box: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        return self.regress(self.convs(x), obj_index, box)


BOX_FEATURES = 6


def roi_box_features(
    box_xywh: torch.Tensor, roi_center_px: torch.Tensor, roi_size_px: torch.Tensor
) -> torch.Tensor:
    """The input box in ROI units, what ``PatchPnP(box_features=6)`` reads beside the maps: its corners
    (x0, y0, x1, y1) relative to the ROI's top-left corner and ln(w), ln(h), all over the ROI side.

    Why: SITE's depth is ln(t_z s / (f d)), the ROI side over the object's projected diameter; the
    box edges give that extent to a fraction of a pixel, a 16 x 16 mask only to ~1/16.
    Shape: box_xywh (B, 4) full-image px, roi_center_px (B, 2), roi_size_px (B,) -> (B, 6).
    """
    s = roi_size_px.reshape(-1, 1).to(box_xywh.dtype)
    x0 = (box_xywh[:, :2] - (roi_center_px.to(box_xywh.dtype) - s / 2)) / s
    wh = box_xywh[:, 2:].clamp(min=1.0) / s
    return torch.cat([x0, x0 + wh, wh.log()], 1)


def batch_box_features(batch: dict) -> torch.Tensor:
    """``roi_box_features`` of a batch's (or a map cache's) ``box_xywh``, ``roi_center_px`` and
    ``roi_size_px``. Shape: -> (B, BOX_FEATURES)."""
    return roi_box_features(batch["box_xywh"], batch["roi_center_px"], batch["roi_size_px"])
