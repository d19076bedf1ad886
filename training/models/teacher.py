"""PPP-Net teacher: polarimetric fusion stem, one or two encoders (ResNet or EfficientNet-Lite0), a skip
decoder and Patch-PnP.

    pol (4 x RGB) --shared 3x3--> concat --1x1--> (+ AoLP, DoLP) --3x3--> ResNet A --+
    priors (3 x normal + valid) --shared 3x3--> concat --1x1--> ResNet B ----------------+ (only polrgb+phyn)
                                                                                         |  concat per level
    decoder (skips) -> mask, NOCS, normals at R/4 -> [(nocs - 0.5) * extent, coords2d, normals] -> Patch-PnP
                                                     (``pnp_masked``: object maps x mask, + mask)
                                                                      -> rot6d (allocentric), SITE (dx, dy, z)

For ``rgb`` the encoder sees S0 only (no fusion stem); the second encoder exists only with priors.
"""

from __future__ import annotations

from pathlib import Path

import torch
import torchvision
from torch import nn

from ..checkpoint import read_pretrained_state_dict
from ..config import ModelConfig
from .heads import BOX_FEATURES, Decoder, GeometryHead, PatchPnP, batch_box_features, conv_block, norm2d

_STAGE_CHANNELS = [64, 128, 256, 512]


class SharedBranchStem(nn.Module):
    """One 3x3 conv shared by all branches (polariser angles or priors), then concat and a 1x1 mix.

    Shape: x (B, N, C, R, R) -> (B, out, R, R).
    """

    def __init__(self, n_branches: int, cin: int, stem: int, out: int, norm: str):
        super().__init__()
        self.shared = conv_block(cin, stem, norm)
        self.mix = nn.Sequential(
            nn.Conv2d(n_branches * stem, out, 1, bias=False), norm2d(norm, out), nn.ReLU(True)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, N = x.shape[:2]
        y = self.shared(x.flatten(0, 1))
        return self.mix(y.reshape(B, N * y.shape[1], *y.shape[2:]))


class PriorStem(SharedBranchStem):
    """The three prior normals, each with the validity mask as a 4th channel (priors are undefined
    off-object), through one shared 3x3 conv.

    Shape: priors (B, 9, R, R), valid_in (B, 1, R, R) -> (B, out, R, R).
    """

    def __init__(self, stem: int, out: int, norm: str):
        super().__init__(3, 4, stem, out, norm)

    def forward(self, priors: torch.Tensor, valid_in: torch.Tensor) -> torch.Tensor:
        B, _, H, W = priors.shape
        valid = valid_in.to(priors.dtype).unsqueeze(1).expand(B, 3, 1, H, W)
        return super().forward(torch.cat([priors.reshape(B, 3, 3, H, W), valid], 2))


class PolStem(nn.Module):
    """Four polariser RGB crops (shared conv) fused with AoLP (cos 2φ, sin 2φ) and DoLP.

    Shape: pol (B, 4, 3, R, R), aolp (B, 2, R, R), dolp (B, 1, R, R) -> (B, out, R, R).
    """

    def __init__(self, stem: int, out: int, norm: str):
        super().__init__()
        self.angles = SharedBranchStem(4, 3, stem, out, norm)
        self.fuse = conv_block(out + 3, out, norm)

    def forward(self, pol, aolp, dolp):
        return self.fuse(torch.cat([self.angles(pol), aolp, dolp], 1))


class ResNetEncoder(nn.Module):
    """torchvision ResNet (weights=None) truncated to ``stages`` layers, with a new first conv.

    Shape: x (B, cin, R, R) -> list of (B, C_i, R/2**(i+2), R/2**(i+2)) for i < stages.
    """

    def __init__(self, backbone: str, stages: int, cin: int, norm: str):
        super().__init__()
        norm_layer = nn.BatchNorm2d if norm == "batch" else (lambda c: norm2d("group", c))
        net = getattr(torchvision.models, backbone)(weights=None, norm_layer=norm_layer)
        net.conv1 = nn.Conv2d(cin, 64, 7, 2, 3, bias=False)
        self.stem = nn.Sequential(net.conv1, net.bn1, net.relu, net.maxpool)
        self.layers = nn.ModuleList([net.layer1, net.layer2, net.layer3, net.layer4][:stages])
        self.channels = _STAGE_CHANNELS[:stages]

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = self.stem(x)
        feats = []
        for layer in self.layers:
            x = layer(x)
            feats.append(x)
        return feats

    def load_backbone(self, path: str | Path) -> list[str]:
        """Initialise from a local torchvision ResNet state_dict; returns the keys left at random init.

        The first conv's weights are averaged over input channels and tiled (scaled) to ``cin``.
        """
        sd = read_pretrained_state_dict(Path(path))
        own = self.state_dict()
        mapped = {}
        for k, v in sd.items():
            if k.startswith("fc."):
                continue
            name = {"conv1.weight": "stem.0.weight"}.get(k)
            if name is None and k.startswith("bn1."):
                name = "stem.1." + k[4:]
            if name is None and k.startswith("layer"):
                idx = int(k[5]) - 1
                name = f"layers.{idx}.{k[7:]}"
            if name not in own:
                continue
            if name == "stem.0.weight" and v.shape != own[name].shape:
                cin = own[name].shape[1]
                v = v.mean(1, keepdim=True).repeat(1, cin, 1, 1) * (v.shape[1] / cin)
            if v.shape == own[name].shape:
                mapped[name] = v
        self.load_state_dict(mapped, strict=False)
        return sorted(set(own) - set(mapped))


def make_encoder(cfg: ModelConfig, cin: int) -> nn.Module:
    """The encoder ``cfg.backbone`` names, taking ``cin`` channels; both kinds return the feature list
    at strides 4..32 (``stages`` levels) and expose ``channels`` and ``load_backbone``."""
    if cfg.backbone == "efficientnet_lite0":
        from .efficientnet import EfficientNetLite0Encoder

        return EfficientNetLite0Encoder(cfg.stages, cin, cfg.norm)
    return ResNetEncoder(cfg.backbone, cfg.stages, cin, cfg.norm)


class PPPNet(nn.Module):
    """The supervised teacher. See the module docstring for the data flow.

    forward(inputs, coords2d, obj_index, extent_m) with inputs a dict holding, by modality,
    ``rgb`` (B, 3, R, R) | ``pol`` (B, 4, 3, R, R), ``aolp`` (B, 2, R, R), ``dolp`` (B, 1, R, R)
    [+ ``priors`` (B, 9, R, R), ``valid_in`` (B, 1, R, R)] [+ with ``pnp_box``: ``box_xywh`` (B, 4),
    ``roi_center_px`` (B, 2), ``roi_size_px`` (B,), the batch's own fields].
    Shape: coords2d (B, 2, O, O), obj_index (B,), extent_m (B, 3) ->
    dict mask_logit / mask (B, 1, O, O), nocs (B, 3, O, O), [normals (B, 3, O, O)], rot6d (B, 6), site (B, 3).
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        f = cfg.fused_channels
        if cfg.modality == "rgb":
            self.pol_stem = None
            cin = 3
        else:
            self.pol_stem = PolStem(cfg.stem_channels, f, cfg.norm)
            cin = f
        self.encoder = make_encoder(cfg, cin)
        chans = list(self.encoder.channels)
        if cfg.modality == "polrgb+phyn":
            self.prior_stem = PriorStem(cfg.stem_channels, f, cfg.norm)
            self.prior_encoder = make_encoder(cfg, f)
            chans = [2 * c for c in chans]
        else:
            self.prior_stem = None
            self.prior_encoder = None
        self.decoder = Decoder(chans, cfg.decoder_channels, cfg.norm)
        self.geometry = GeometryHead(cfg.decoder_channels, cfg.num_classes, cfg.use_normals, cfg.norm)
        pnp_in = 3 + 2 + (3 if cfg.use_normals else 0) + (1 if cfg.pnp_masked else 0)
        nbox = BOX_FEATURES if cfg.pnp_box else 0
        fc = tuple(cfg.pnp_fc)
        self.pnp = PatchPnP(pnp_in, cfg.output_size, cfg.pnp_channels, fc, cfg.num_classes, nbox)
        if cfg.pretrained_path:
            path = cfg.pretrained_path
            if path == "auto":  # the installed extra's file, never a download
                from .efficientnet import lite0_weights_path

                path = lite0_weights_path()
            for enc in (self.encoder, self.prior_encoder):
                if enc is not None:
                    enc.load_backbone(path)

    def set_site_mean(self, mean: torch.Tensor) -> None:
        """The training set's mean SITE target per class (``PoseFC``). Shape: (num_classes, 3)."""
        self.pnp.set_site_mean(mean)

    def forward(
        self,
        inputs: dict[str, torch.Tensor],
        coords2d: torch.Tensor,
        obj_index: torch.Tensor,
        extent_m: torch.Tensor,
    ) -> dict[str, torch.Tensor]:
        if self.pol_stem is None:
            x = inputs["rgb"]
        else:
            x = self.pol_stem(inputs["pol"], inputs["aolp"], inputs["dolp"])
        feats = self.encoder(x)
        if self.prior_encoder is not None:
            p = self.prior_stem(inputs["priors"], inputs["valid_in"])
            feats = [torch.cat(ab, 1) for ab in zip(feats, self.prior_encoder(p), strict=True)]
        out = self.geometry(self.decoder(feats), obj_index)
        mask = out["mask"] if self.cfg.pnp_masked else None
        pnp_in = pnp_input(out["nocs"], extent_m, coords2d, out.get("normals"), mask)
        pnp_in = scale_grad(pnp_in, self.cfg.pnp_input_grad)
        box = None
        if self.cfg.pnp_box:
            box = batch_box_features(inputs)
        out["rot6d"], out["site"] = self.pnp(pnp_in, obj_index, box)
        return out


def pnp_input(
    nocs: torch.Tensor,
    extent_m: torch.Tensor,
    coords2d: torch.Tensor,
    normals: torch.Tensor | None = None,
    mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """Patch-PnP's input maps: [(nocs - 0.5) * extent (object coordinates about the box centre, m),
    coords2d, normals]; with ``mask`` the object maps are multiplied by it and it is appended.

    Shape: nocs (B, 3, O, O), extent_m (B, 3), coords2d (B, 2, O, O), normals (B, 3, O, O),
    mask (B, 1, O, O) -> (B, 5 [+ 3] [+ 1], O, O).
    """
    m = 1.0 if mask is None else mask
    xyz = (nocs - 0.5) * extent_m.to(nocs.dtype)[:, :, None, None] * m
    maps = [xyz, coords2d.to(xyz.dtype)] + ([normals * m] if normals is not None else [])
    return torch.cat(maps + ([mask] if mask is not None else []), 1)


def scale_grad(x: torch.Tensor, scale: float) -> torch.Tensor:
    """``x`` in the forward pass; its gradient times ``scale`` in the backward pass (0: detached)."""
    if scale == 1.0:
        return x
    if scale == 0.0:
        return x.detach()
    return x.detach() + scale * (x - x.detach())
