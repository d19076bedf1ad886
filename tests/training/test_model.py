"""PPP-Net teacher: output shapes per modality, which inputs each modality reads, class selection, weights."""

import functools

import pytest
import torch
import torchvision

from training.checkpoint import CheckpointError, read_pretrained_state_dict
from training.config import ConfigError, field_help, from_dict, resolve, to_dict
from training.models import build_model
from training.models.heads import select_class

pytestmark = pytest.mark.usefixtures("one_torch_thread")

B = 3


def _inputs(R, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {
        "rgb": torch.rand(B, 3, R, R, generator=g),
        "pol": torch.rand(B, 4, 3, R, R, generator=g),
        "aolp": torch.rand(B, 2, R, R, generator=g) * 2 - 1,
        "dolp": torch.rand(B, 1, R, R, generator=g),
        "priors": torch.rand(B, 9, R, R, generator=g) * 2 - 1,
        "valid_in": torch.ones(B, 1, R, R),
    }


def _run(model, cfg, inputs):
    O = cfg.model.output_size
    coords = torch.linspace(-1, 1, O)
    coords2d = torch.stack(torch.meshgrid(coords, coords, indexing="xy"))[None].expand(B, 2, O, O)
    with torch.no_grad():
        return model(inputs, coords2d, torch.tensor([0, 1, 1]), torch.tensor([[0.1, 0.05, 0.2]] * B))


@pytest.mark.parametrize("modality", ["rgb", "polrgb", "polrgb+phyn"])
@pytest.mark.parametrize("use_normals", [True, False])
def test_forward_shapes(modality, use_normals):
    cfg = resolve(
        "tiny", {"model.modality": modality, "model.use_normals": use_normals, "model.num_classes": 2}
    )
    model = build_model(cfg.model).eval()
    out = _run(model, cfg, _inputs(cfg.model.input_size))
    O = cfg.model.output_size
    assert out["mask"].shape == (B, 1, O, O) and out["nocs"].shape == (B, 3, O, O)
    assert out["rot6d"].shape == (B, 6) and out["site"].shape == (B, 3)
    assert ("normals" in out) == use_normals
    assert model.pnp.convs[0].in_channels == (8 if use_normals else 5)
    assert (model.prior_encoder is not None) == (modality == "polrgb+phyn")
    assert (model.pol_stem is None) == (modality == "rgb")
    if use_normals:
        torch.testing.assert_close(out["normals"].norm(dim=1), torch.ones(B, O, O), atol=1e-5, rtol=0)
    assert ((out["nocs"] >= 0) & (out["nocs"] <= 1)).all() and torch.isfinite(out["rot6d"]).all()


@pytest.mark.parametrize("scale", [0.0, 0.5])
def test_pnp_input_grad_scales_the_pose_gradient_into_the_maps(scale):
    """The pose outputs' gradient reaching the geometry head is ``pnp_input_grad`` times the end-to-end
    one (0: none), while the pose head's own gradient and every forward value stay the same."""
    grads, outs = {}, {}
    for s in (1.0, scale):
        cfg = resolve("tiny", {"model.modality": "polrgb", "model.num_classes": 2, "model.pnp_input_grad": s})
        model = build_model(cfg.model, seed=0).double()
        O = cfg.model.output_size
        coords2d = torch.rand(B, 2, O, O, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
        inputs = {k: v.double() for k, v in _inputs(cfg.model.input_size).items()}
        out = model(inputs, coords2d, torch.tensor([0, 1, 1]), torch.tensor([[0.1, 0.05, 0.2]] * B).double())
        (out["rot6d"].sum() + out["site"].sum()).backward()
        w = model.geometry.out.weight
        grads[s] = (torch.zeros_like(w) if w.grad is None else w.grad.clone(), model.pnp.fc_rot.weight.grad)
        outs[s] = out["rot6d"].detach()
    torch.testing.assert_close(outs[scale], outs[1.0])
    torch.testing.assert_close(grads[scale][1], grads[1.0][1])  # the pose head learns as before
    assert grads[1.0][0].abs().max() > 0
    torch.testing.assert_close(grads[scale][0], scale * grads[1.0][0])


@functools.cache
def _model(modality):
    cfg = resolve("tiny", {"model.modality": modality, "model.num_classes": 2})
    return build_model(cfg.model).eval(), cfg


def _changes(modality, key):
    model, cfg = _model(modality)
    a = _inputs(cfg.model.input_size)
    b = dict(a)
    b[key] = _inputs(cfg.model.input_size, seed=1)[key]
    oa, ob = _run(model, cfg, a), _run(model, cfg, b)
    return not torch.allclose(oa["rot6d"], ob["rot6d"]) or not torch.allclose(oa["mask"], ob["mask"])


def test_modalities_read_only_their_inputs():
    assert _changes("rgb", "rgb") and not _changes("rgb", "pol") and not _changes("rgb", "priors")
    assert _changes("polrgb", "pol") and _changes("polrgb", "dolp") and _changes("polrgb", "aolp")
    assert not _changes("polrgb", "rgb") and not _changes("polrgb", "priors")
    assert _changes("polrgb+phyn", "priors") and _changes("polrgb+phyn", "pol")


def test_select_class_picks_each_samples_group():
    x = torch.arange(2 * 3 * 2, dtype=torch.float32).reshape(2, 6, 1, 1).expand(2, 6, 2, 2)
    y = select_class(x, torch.tensor([2, 0]), per_class=2)
    assert y.shape == (2, 2, 2, 2)
    assert y[0, :, 0, 0].tolist() == [4.0, 5.0] and y[1, :, 0, 0].tolist() == [6.0, 7.0]


def test_class_heads_are_independent():
    cfg = resolve("tiny", {"model.modality": "polrgb", "model.num_classes": 2})
    model = build_model(cfg.model).eval()
    inp = _inputs(cfg.model.input_size)
    before = _run(model, cfg, inp)
    with torch.no_grad():  # perturb only class 0's rotation outputs
        model.pnp.fc_rot.bias[:6] += 1.0
    after = _run(model, cfg, inp)
    assert not torch.allclose(before["rot6d"][0], after["rot6d"][0])  # sample 0 is class 0
    torch.testing.assert_close(before["rot6d"][1:], after["rot6d"][1:])


def test_build_is_seeded_and_leaves_global_rng_alone():
    cfg = resolve("tiny")
    state = torch.get_rng_state()
    a, b, c = build_model(cfg.model, seed=3), build_model(cfg.model, seed=3), build_model(cfg.model, seed=4)
    assert torch.equal(torch.get_rng_state(), state)
    pa, pb, pc = (torch.cat([p.flatten() for p in m.parameters()]) for m in (a, b, c))
    assert torch.equal(pa, pb) and not torch.equal(pa, pc)


def test_local_pretrained_weights_load(tmp_path):
    ref = torchvision.models.resnet18(weights=None)
    path = tmp_path / "r18.pth"
    torch.save(ref.state_dict(), path)
    cfg = resolve(
        "tiny", {"model.norm": "batch", "model.pretrained_path": str(path), "model.modality": "polrgb"}
    )
    model = build_model(cfg.model)
    torch.testing.assert_close(model.encoder.layers[1][0].conv1.weight, ref.layer2[0].conv1.weight)
    w = ref.conv1.weight.mean(1, keepdim=True) * 3 / cfg.model.fused_channels
    torch.testing.assert_close(model.encoder.stem[0].weight, w.expand_as(model.encoder.stem[0].weight))
    with pytest.raises(FileNotFoundError, match="pretrained_path"):
        build_model(resolve("tiny", {"model.pretrained_path": str(tmp_path / "missing.pth")}).model)


@pytest.mark.parametrize("zip_format", [True, False], ids=["zip", "legacy"])
def test_local_pretrained_weights_in_either_torch_format(tmp_path, zip_format):
    """Published ImageNet weights often come in torch's pre-1.6 (non-zip) format: both load, and a
    truncated legacy file is a CheckpointError naming the file, not an EOFError traceback."""
    ref = torchvision.models.resnet18(weights=None).state_dict()
    path = tmp_path / "r18.pth"
    torch.save(ref, path, _use_new_zipfile_serialization=zip_format)
    sd = read_pretrained_state_dict(path)
    assert sd.keys() == ref.keys() and all(torch.equal(sd[k], ref[k]) for k in ref)
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(CheckpointError, match=r"r18\.pth.*not a readable state_dict"):
        read_pretrained_state_dict(path)


def test_config_validation_and_round_trip():
    cfg = resolve("cpu-small", {"model.modality": "rgb"})
    assert from_dict(to_dict(cfg)) == cfg
    with pytest.raises(ConfigError, match="model.modality"):
        resolve("tiny", {"model.modality": "depth"})
    with pytest.raises(ConfigError, match="model.output_size"):
        resolve("tiny", {"model.output_size": 16})
    with pytest.raises(ConfigError, match="train.nope"):
        resolve("tiny", {"train.nope": 1})
    with pytest.raises(ConfigError, match="model.stages: expected int"):
        resolve("tiny", {"model.stages": "3"})
    assert resolve("tiny", {"optim.milestones": [0.5]}).optim.milestones == (0.5,)
    with pytest.raises(ConfigError, match="preset"):
        resolve("huge")
    paper = resolve("paper")
    assert (paper.model.backbone, paper.model.input_size, paper.model.output_size) == ("resnet34", 256, 64)
    assert (paper.train.batch_size, paper.optim.lr) == (8, 2e-4)
    assert "modality" in field_help(type(cfg.model)) and "rgb" in field_help(type(cfg.model))["modality"]


def test_cpu_roi96_preset_gives_thin_objects_more_output_pixels():
    small, roi96 = resolve("cpu-small"), resolve("cpu-roi96", {"model.num_classes": 2})
    assert (roi96.model.input_size, roi96.model.output_size) == (96, 24)
    assert roi96.preset == "cpu-roi96" and roi96.train == small.train and roi96.optim == small.optim
    model = build_model(roi96.model).eval()
    out = _run(model, roi96, _inputs(96))
    assert out["nocs"].shape == (B, 3, 24, 24) and out["site"].shape == (B, 3)
