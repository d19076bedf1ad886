"""datagen.config's pydantic schema: key paths from error locations, unknown keys, the JSON schema,
``ConfigError`` as a ``Polar6dError``, and validation that reads no mesh file."""

from __future__ import annotations

import pickle

import pytest

from datagen.config import ConfigError, SceneConfig, load_config
from polar6d.errors import Polar6dError
from tests.datagen.test_config import BASE, cfg_with


def _error(data: dict) -> ConfigError:
    with pytest.raises(ConfigError) as e:
        load_config(data)
    return e.value


@pytest.mark.parametrize(
    "paths, key_path, reason",
    [
        (
            {"lighting.lights": [{"type": "point"}, {"type": "area", "count": 40}]},
            "lighting.lights[1].count",
            "must be <= 32, got 40",
        ),
        (
            {"objects[1].symmetry": {"symmetries_continuous": [{"axis": [0, 0, 1]}, {"axis": [0, 1]}]}},
            "objects[1].symmetry.symmetries_continuous[1].axis",
            "expected 3 values, got 2",
        ),
        (
            {"objects[1].material": {"preset": "ceramic", "color": {"rgb": [0.1, "x", 0.1]}}},
            "objects[1].material.color.rgb",
            "expected a number, got str 'x'",
        ),
        (
            {"dataset.splits": {"train": {"scenes": 1, "frames_per_scene": 2.5}}},
            "dataset.splits.train.frames_per_scene",
            "expected an integer, got 2.5",
        ),
        ({"camera.roll": [0, 200]}, "camera.roll", "must be <= 180.0, got 200.0"),
        (
            {"distractors.materials": ["plastic_matte", "lambertian"]},
            "distractors.materials[1]",
            "preset 'lambertian' renders as Mitsuba 'diffuse'",
        ),
    ],
)
def test_key_path_comes_from_the_error_location(paths, key_path, reason):
    e = _error(cfg_with(**paths))
    assert e.key_path == key_path
    assert e.reason.startswith(reason) and str(e).startswith(f"{key_path}: {reason}")


def test_sensor_override_key_path_from_the_camera_schema():
    e = _error(cfg_with(sensor={"preset": "IMX250MZR", "overrides": {"read_noise_e": 1.0, "bit_depth": 20}}))
    assert str(e) == "sensor.overrides.bit_depth: must be in 1..16 (raw is stored as uint16), got 20"
    e = _error(cfg_with(sensor={"preset": "IMX250MZR", "overrides": {"black_level_dn": 5000.0}}))
    assert str(e) == "sensor.overrides.black_level_dn: must be in [0, 4095) for 12 bits, got 5000.0"


def test_unknown_keys_are_refused_outermost_first():
    e = _error(cfg_with(**{"objects[0].material": {"preset": "ceramic", "shine": 1}}))
    assert e.key_path == "objects[0].material.shine"
    assert e.reason == "unknown key (known: preset, roughness, ior, color, conductor, allow_depolarising)"
    # an unknown top-level key is reported before a wrong value deeper down (a misspelt section)
    e = _error(cfg_with(rendr={"spp": 4}, **{"camera.roll": "x"}))
    assert e.key_path == "rendr" and e.reason.startswith("unknown key (known: objects, dataset,")
    assert SceneConfig.model_config["extra"] == "forbid"


def test_config_error_is_a_picklable_polar6d_error():
    e = _error(cfg_with(**{"render.spp": 0}))
    assert isinstance(e, Polar6dError) and isinstance(e, ValueError)
    assert (e.key_path, e.reason) == ("render.spp", "must be >= 1, got 0")
    again = pickle.loads(pickle.dumps(e))
    assert type(again) is ConfigError and str(again) == str(e) and again.key_path == "render.spp"


def test_validation_reads_no_mesh_file(tmp_path):
    o = {"obj_id": 7, "mesh": "meshes/gone.ply", "prior_eta": 1.5, "material": {"preset": "glass"}}
    cfg = load_config({**BASE, "objects": [*BASE["objects"], o]}, base_dir=tmp_path)
    mesh = cfg.objects[2]
    assert mesh.mesh == str((tmp_path / "meshes" / "gone.ply").resolve())  # path arithmetic only
    assert mesh.name == "gone" and mesh.transparent is True


def test_explicitly_given_preset_is_read_from_the_fields_set():
    K = BASE["camera"]["K"]
    cfg = load_config({**BASE, "camera": {"K": K, "resolution": [64, 48], "preset": None}})
    assert cfg.camera.preset is None and "preset" in cfg.camera.model_fields_set
    e = _error({**BASE, "camera": {"K": K, "resolution": [64, 48], "preset": "IMX250_612x512"}})
    assert str(e) == "camera.preset: give either 'preset' or 'K' + 'resolution', not both"


def test_json_schema_carries_docs_bounds_and_kinds():
    schema = SceneConfig.model_json_schema()
    roll = schema["$defs"]["CameraConfig"]["properties"]["roll"]
    assert (
        roll["x-kind"] == "range" and roll["items"]["minimum"] == -180.0 and roll["items"]["maximum"] == 180.0
    )
    assert roll["description"].startswith("in-plane roll") and roll["default"] == [-10.0, 10.0]
    assert schema["$defs"]["ObjectConfig"]["properties"]["unit"]["enum"] == ["mm", "cm", "m"]
