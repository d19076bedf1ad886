"""benchmarks/physics_direction.py's cause separation: the zenith bins and the measured DoLP replaced
by the diffuse model, shuffled residuals, the per-zenith mean and the debiased residuals, against
closed forms on tiny maps made here."""

import importlib.util
import math
from pathlib import Path

import pytest
import torch

from polarimetry import inverse_model
from training.diffrender import CropRender

REPO = Path(__file__).resolve().parents[2]


def _load():
    spec = importlib.util.spec_from_file_location(
        "physics_direction", REPO / "benchmarks" / "physics_direction.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


pd = _load()
K = torch.tensor([[100.0, 0.0, 1.0], [0.0, 100.0, 1.0], [0.0, 0.0, 1.0]])  # pixel (1, 1) on the axis


def _tilted(deg: float) -> torch.Tensor:
    """A 3 x 3 normal map, every normal tilted by ``deg`` from -z about the y axis. -> (3, 3, 3)."""
    t = math.radians(deg)
    return torch.tensor([math.sin(t), 0.0, -math.cos(t)]).expand(3, 3, 3).clone()


@pytest.mark.parametrize("deg, expected", [(0.0, 0), (45.0, 7), (89.5, 14)])
def test_zenith_bins_on_the_optical_axis(deg, expected):
    assert int(pd.zenith_bins(_tilted(deg), K)[1, 1]) == expected


def test_zenith_bins_follow_the_ray_off_axis():
    # pixel (0, 1) looks along normalise((-1, 0, 100)): a normal facing that ray has zenith 0 there,
    # while the axis pixel sees it 0.57 deg off (still bin 0) and a 7 deg tilt lands in bin 1 on axis
    d = torch.nn.functional.normalize(torch.tensor([-1.0, 0.0, 100.0]), dim=0)
    n = (-d).expand(3, 3, 3).clone()
    assert int(pd.zenith_bins(n, K)[1, 0]) == 0
    assert int(pd.zenith_bins(_tilted(7.0), K)[1, 1]) == 1


def _maps():
    g = torch.Generator().manual_seed(3)
    rho = torch.rand(4, 5, generator=g)
    rho_d = torch.rand(4, 5, generator=g) * 0.3
    inside = torch.zeros(4, 5, dtype=torch.bool)
    inside[1:3, 1:4] = True
    zbin = torch.randint(0, 15, (4, 5), generator=g)
    zmean = torch.linspace(0.0, 0.28, 15)
    return rho, rho_d, inside, zbin, zmean


@pytest.mark.parametrize("kind", pd.DOLP_KINDS)
def test_replace_dolp_keeps_the_measurement_outside_the_object(kind):
    rho, rho_d, inside, zbin, zmean = _maps()
    new = pd.replace_dolp(kind, rho, rho_d, inside, zbin, zmean, torch.Generator().manual_seed(0))
    assert torch.equal(new[~inside], rho[~inside])


def test_replace_dolp_closed_forms():
    rho, rho_d, inside, zbin, zmean = _maps()

    def rep(kind, seed=0):
        return pd.replace_dolp(kind, rho, rho_d, inside, zbin, zmean, torch.Generator().manual_seed(seed))

    assert torch.equal(rep("measured"), rho)
    assert torch.equal(rep("model")[inside], rho_d[inside])
    assert torch.equal(rep("zenith-mean")[inside], zmean[zbin][inside])
    assert torch.allclose(rep("debiased")[inside], (rho_d + rho - zmean[zbin])[inside])
    # shuffled: the same residuals, in another order, the same order for the same seed
    resid, shuffled = (rho - rho_d)[inside], (rep("shuffled") - rho_d)[inside]
    assert torch.allclose(shuffled.sort().values, resid.sort().values, atol=1e-6)
    assert not torch.allclose(shuffled, resid)
    assert torch.equal(rep("shuffled", 1), rep("shuffled", 1))
    with pytest.raises(ValueError, match="--dolp"):
        rep("noisy")


def _record(oid: int, deg: float, rho_value: float, covered: slice) -> dict:
    """One instance as ``_instances`` yields it, for a 3 x 3 crop whose normals are all tilted by
    ``deg``: the render's interior is the centre pixel, the visible mask the ``covered`` columns."""
    n = _tilted(deg)[None].expand(5, 3, 3, 3)
    interior = torch.zeros(5, 3, 3, dtype=torch.bool)
    interior[:, 1, 1] = True
    valid = torch.zeros(3, 3, dtype=torch.bool)
    valid[:, covered] = True
    out = CropRender(interior.float(), n, interior, interior)
    return {"oid": oid, "out": out, "K": K.expand(5, 3, 3), "eta": 1.5, "rho": torch.full((3, 3), rho_value),
            "valid": valid}  # fmt: skip


def test_object_pixels_and_zenith_means():
    every, left = slice(0, 3), slice(0, 1)
    recs = [_record(1, 45.0, 0.2, every), _record(1, 45.0, 0.4, every), _record(1, 45.0, 0.9, left),
            _record(2, 10.0, 0.1, every)]  # fmt: skip
    rho_d, aolp_d, inside, zb = pd._object_pixels(recs[0])
    ref = inverse_model(_tilted(45.0)[None], torch.tensor(1.5).reshape(1, 1, 1), K=K[None])
    assert torch.allclose(rho_d, ref.rho_d[0]) and torch.allclose(aolp_d, ref.aolp_d[0])
    assert inside.sum() == 1 and bool(inside[1, 1]) and int(zb[1, 1]) == 7
    means = pd._zenith_means(recs)
    # object 1, bin 7: the mean of the two instances whose centre pixel is visible (the third's is not)
    assert means[1][7] == pytest.approx(0.3) and means[1].count_nonzero() == 1
    assert means[2][1] == pytest.approx(0.1) and means[2].count_nonzero() == 1


def test_linpol_along_the_diffuse_orientation():
    rho, aolp_d = torch.tensor([0.3, 0.3, 0.3]), torch.tensor([0.4, 0.4, 0.4])
    phi = aolp_d + torch.tensor([0.0, math.pi / 2, math.pi / 4])  # diffuse, specular, between
    assert torch.allclose(pd.linpol_along(rho, phi, aolp_d), torch.tensor([0.3, -0.3, 0.0]), atol=1e-6)


def test_oracle_error_closed_forms():
    rho, c, aolp_d = torch.full((3,), 0.3), torch.full((3,), 0.1), torch.full((3,), 1.2)
    phi = aolp_d + torch.tensor([0.0, math.pi / 2, math.pi / 4])
    assert torch.allclose(pd.oracle_error("dolp-oracle", rho, phi, aolp_d, c), torch.full((3,), 0.2))
    # the linear polarisation (rho cos 2phi, rho sin 2phi) against c along the diffuse orientation:
    # parallel |rho - c|, crossed rho + c, at 45 deg sqrt(rho^2 + c^2)
    ref = torch.tensor([0.2, 0.4, math.sqrt(0.1)])
    assert torch.allclose(pd.oracle_error("linpol-oracle", rho, phi, aolp_d, c), ref, atol=1e-6)


def test_linpol_zenith_means_sign_follows_the_orientation():
    ref = inverse_model(_tilted(45.0)[None], torch.tensor(1.5).reshape(1, 1, 1), K=K[None])
    recs = [_record(1, 45.0, 0.2, slice(0, 3)), _record(1, 45.0, 0.4, slice(0, 3))]
    recs[0]["phi"] = ref.aolp_d[0]  # polarised as diffuse reflection: +0.2
    recs[1]["phi"] = ref.aolp_d[0] + math.pi / 2  # as specular: -0.4
    means = pd._zenith_means(recs, "linpol")
    assert means[1][7] == pytest.approx(-0.1, abs=1e-6) and means[1].count_nonzero() == 1
