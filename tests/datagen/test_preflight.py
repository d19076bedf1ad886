"""datagen.preflight: the checks that read mesh files and ask the machine, after pure validation."""

from __future__ import annotations

import pytest

import datagen.preflight as preflight_module
from datagen.config import ConfigError, load_config
from datagen.preflight import preflight
from tests.datagen.test_config import BASE, TETRA, cfg_with, write_obj


def _with_mesh(mesh: str) -> dict:
    o = {"obj_id": 9, "mesh": mesh, "prior_eta": 1.5, "material": {"preset": "plastic_glossy"}}
    return {**BASE, "objects": [o, *BASE["objects"]]}


def test_missing_mesh_loads_then_fails_preflight(tmp_path):
    cfg = load_config(_with_mesh("gone.ply"), base_dir=tmp_path)  # pure: no file read
    with pytest.raises(ConfigError) as e:
        preflight(cfg)
    missing = (tmp_path / "gone.ply").resolve()
    assert str(e.value) == f"objects[0].mesh: mesh file not found: {missing}"
    assert e.value.key_path == "objects[0].mesh"


def test_good_mesh_and_builtins_pass(tmp_path):
    write_obj(tmp_path / "tetra.obj", TETRA)
    preflight(load_config(_with_mesh("tetra.obj"), base_dir=tmp_path))
    preflight(load_config(BASE))


def test_mesh_without_triangles_names_the_file(tmp_path):
    write_obj(tmp_path / "points.obj", TETRA, faces=())
    with pytest.raises(ConfigError, match=r"^objects\[0\]\.mesh: .*points\.obj"):
        preflight(load_config(_with_mesh("points.obj"), base_dir=tmp_path))


def test_render_buffers_against_physical_ram(monkeypatch):
    cfg = load_config(cfg_with(**{"render.spp": 1024}))  # 64*48*1024*64 B = 0.19 GiB
    monkeypatch.setattr(preflight_module, "physical_ram_bytes", lambda: 2**27)  # 0.125 GiB
    with pytest.raises(
        ConfigError, match=r"^camera\.resolution: 64x48 at 1024 spp needs ~0\.2 GiB.* 0\.1 GiB"
    ):
        preflight(cfg)
    monkeypatch.setattr(preflight_module, "physical_ram_bytes", lambda: 2**30)
    preflight(cfg)
    assert preflight_module.physical_ram_bytes() == 2**30
