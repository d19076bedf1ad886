"""The training config schema: key paths on every error, strict types, round trips, presets."""

import json
import pickle

import pytest

from polar6d.errors import Polar6dError
from training.config import (
    PRESETS,
    ConfigError,
    ModelConfig,
    PretrainConfig,
    field_help,
    from_dict,
    resolve,
    to_dict,
)


def test_a_bad_value_is_a_config_error_with_the_key_path():
    with pytest.raises(ConfigError) as info:
        resolve("cpu-small", {"model.stages": 9})
    e = info.value
    assert isinstance(e, Polar6dError)
    assert (e.key_path, e.reason, str(e)) == (
        "model.stages",
        "must be <= 4, got 9",
        "model.stages: must be <= 4, got 9",
    )


@pytest.mark.parametrize(
    "overrides, message",
    [
        (
            {"model.modality": "depth"},
            "model.modality: must be one of ('rgb', 'polrgb', 'polrgb+phyn'), got 'depth'",
        ),
        ({"model.stages": "3"}, "model.stages: expected int, got '3'"),
        ({"model.stages": True}, "model.stages: expected int, got True"),
        ({"train.amp": 1}, "train.amp: expected bool, got 1"),
        ({"optim.lr": 0}, "optim.lr: must be > 0, got 0"),
        (
            {"model.input_size": 36},
            "model.input_size: must be >= 8 and divisible by 8 (2**(stages+1)), got 36",
        ),
        ({"model.output_size": 16}, "model.output_size: must be input_size / 4 = 8, got 16"),
        ({"model.pnp_fc": [0, 2]}, "model.pnp_fc[0]: must be >= 1, got 0"),
        ({"model.pnp_fc": [1]}, "model.pnp_fc: too few items, got [1]"),
        ({"optim.milestones": [0.5, 1.5]}, "optim.milestones[1]: must be < 1, got 1.5"),
        ({"train.objects": []}, "train.objects: too few items, got []"),
        ({"train.max_steps": "x"}, "train.max_steps: expected int, got 'x'"),
        # a zero interval would divide by zero in the training loop
        ({"train.log_every": 0}, "train.log_every: must be >= 1, got 0"),
        ({"train.ckpt_every": 0}, "train.ckpt_every: must be >= 1, got 0"),
        ({"train.val_every": -1}, "train.val_every: must be >= 0, got -1"),
        ({"train.nope": 1}, "train.nope: unknown config key"),
        ({"nokey": 1}, "nokey: unknown config key"),
        ({"preset": "paper"}, "preset: unknown config key"),
    ],
)
def test_error_messages(overrides, message):
    with pytest.raises(ConfigError) as info:
        resolve("tiny", overrides)
    assert str(info.value) == message
    assert info.value.key_path == message.split(": ")[0]


def test_from_dict_refuses_an_extra_key_with_its_path():
    d = to_dict(resolve("tiny"))
    d["optim"]["momentum"] = 0.9
    with pytest.raises(ConfigError) as info:
        from_dict(d)
    assert (info.value.key_path, info.value.reason) == ("optim.momentum", "unknown config key")
    with pytest.raises(ConfigError, match="^model: expected mapping, got 5$"):
        from_dict({"model": 5})


def test_round_trip_through_json_keeps_every_preset():
    for name in PRESETS:
        cfg = resolve(name)
        d = json.loads(json.dumps(to_dict(cfg)))
        assert from_dict(d) == cfg and to_dict(from_dict(d)) == d
        assert isinstance(d["model"]["pnp_fc"], list) and isinstance(cfg.model.pnp_fc, tuple)


def test_an_old_checkpoint_dict_still_loads():
    """The keys a checkpoint written before the schema holds (dataclass asdict, tuples as lists)."""
    old = {
        "preset": "tiny",
        "model": {"backbone": "resnet18", "stages": 2, "pretrained_path": None, "input_size": 32},
        "loss": {"w_rot": 1.0, "mask_loss": "bce"},
        "optim": {"lr": 0.001, "milestones": [0.25, 0.5, 0.75]},
        "train": {"batch_size": 4, "objects": [2, 1], "max_steps": None},
    }
    old["model"].update(output_size=8, pnp_fc=[32, 32], norm="group")
    cfg = from_dict(old)
    assert cfg.model.pnp_fc == (32, 32) and cfg.train.objects == (1, 2) and cfg.optim.milestones[0] == 0.25


def test_assignment_is_validated_and_a_refused_value_is_not_kept():
    cfg = resolve("tiny")
    cfg.model.num_classes = 3
    assert cfg.model.num_classes == 3
    with pytest.raises(ConfigError, match="^model.output_size: must be input_size / 4 = 16, got 8$"):
        cfg.model.input_size = 64
    assert cfg.model.input_size == 32
    with pytest.raises(ConfigError, match="^model.num_classes: must be >= 1, got 0$"):
        cfg.model.num_classes = 0


def test_direct_construction_errors_name_the_section():
    with pytest.raises(ConfigError, match="^model.stages: must be <= 4, got 7$"):
        ModelConfig(stages=7)
    with pytest.raises(ConfigError, match="^model.stages: must be <= 4, got 7$"):
        PretrainConfig(model={"stages": 7})


def test_copy_with_update_and_help():
    m = resolve("tiny").model
    assert m.model_copy(update={"pretrained_path": None}) == m
    assert "rgb" in field_help(ModelConfig)["modality"]
    assert all(field_help(type(s)) for s in (m, resolve("tiny").train))


def test_objects_are_sorted_and_deduplicated():
    assert resolve("tiny", {"train.objects": [3, 1, 3]}).train.objects == (1, 3)


def test_config_error_pickles():
    e = pickle.loads(pickle.dumps(ConfigError("must be >= 1", "train.epochs")))
    assert (type(e), e.key_path, str(e)) == (ConfigError, "train.epochs", "train.epochs: must be >= 1")
