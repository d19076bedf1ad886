"""train.cache_draws: the cached draws are the loader's assembled batches of those epochs, a cached run
trains, resumes exactly and cycles its draws; train.model_points sets L_R's point count."""

import json

import pytest
import torch

from training.config import resolve
from training.data import PoseDataset, collate
from training.input_cache import INPUT_MAPS, CachedDraws
from training.modalities import assemble_inputs
from training.trainer import Trainer

from .fixtures import make_tiny_dataset

pytestmark = pytest.mark.usefixtures("one_torch_thread")

MODALITY = "polrgb+phyn"


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return make_tiny_dataset(tmp_path_factory.mktemp("tiny"), n_frames=3)


def _dataset(data):
    return PoseDataset(data, "train", modality=MODALITY, input_res=32, output_res=8, train=True, seed=3)


def test_cached_draws_are_the_assembled_samples_of_their_epochs(data):
    ds = _dataset(data)
    cache = CachedDraws(ds, MODALITY, draws=2, batch=3)
    assert len(cache) == len(ds)
    for epoch in (0, 1, 2):  # epoch 2 reads draw 0 again
        cache.set_epoch(epoch)
        ds.set_epoch(epoch % 2)
        got = CachedDraws.to_batch(collate([cache[i] for i in range(len(ds))]), torch.device("cpu"))
        want = assemble_inputs(collate([ds[i] for i in range(len(ds))]), MODALITY, "cpu")
        assert set(got) == set(want) - {"stokes"}
        for k, v in want.items():
            if k == "stokes":
                continue
            if k in INPUT_MAPS:  # stored in float16: relative error <= 2^-11 of the value
                assert got[k].dtype == torch.float32
                torch.testing.assert_close(got[k], v, rtol=1e-3, atol=1e-3)
            else:
                assert torch.equal(got[k], v), k
    # the two draws differ (DZI boxes and augmentation), so the comparison above can fail
    assert not torch.equal(cache.fields["roi_center_px"][0], cache.fields["roi_center_px"][1])
    assert (cache.fields["pol"][0].float() - cache.fields["pol"][1].float()).abs().max() > 0.05


def _cfg(**ov):
    base = {
        "train.batch_size": 2,
        "train.device": "cpu",
        "train.threads": 1,
        "train.cache_draws": 2,
        "train.model_points": 50,
        "model.modality": MODALITY,
    }
    return resolve("tiny", {**base, **ov})


def _params(model):
    return torch.cat([p.detach().flatten() for p in model.state_dict().values() if p.is_floating_point()])


def test_cached_run_trains_resumes_exactly_and_uses_model_points(data, tmp_path):
    steps = 7
    full = Trainer(_cfg(**{"train.max_steps": steps}), data, tmp_path / "full", progress=False)
    assert full.train_set.model_points[1].shape == (50, 3)
    full.fit()
    assert full.cached is not None and full.cached.draws == 2
    assert full.epoch >= 2  # crossed into a second pass of draw 0
    part = Trainer(_cfg(**{"train.max_steps": steps}), data, tmp_path / "part", stop_after=3, progress=False)
    part.fit()
    resumed = Trainer(
        _cfg(**{"train.max_steps": steps}), data, tmp_path / "part", resume=True, progress=False
    )
    resumed.fit()
    assert resumed.step == steps
    assert (_params(full.model) - _params(resumed.model)).abs().max().item() <= 1e-6
    assert (_params(full.model) - _params(part.model)).abs().max().item() > 1e-4  # the check can fail
    # with a draw for every epoch the run sees the uncached run's samples: the first loss (same weights)
    # agrees to the maps' float16 rounding (later ones drift apart as Adam amplifies it)
    epochs = full.epoch + 1
    cached = Trainer(_cfg(**{"train.max_steps": steps, "train.cache_draws": epochs}), data, tmp_path / "c")
    plain = Trainer(_cfg(**{"train.max_steps": steps, "train.cache_draws": 0}), data, tmp_path / "plain")
    for tr in (cached, plain):
        tr.progress = False
        tr.fit()
    assert plain.cached is None
    loss = {k: _losses(tmp_path / k) for k in ("full", "c", "plain")}
    assert abs(loss["c"][0] - loss["plain"][0]) < 1e-3 * loss["plain"][0]
    # two draws: the full run equals the every-epoch cache until epoch 2 reads draw 0 again
    first = 2 * full.steps_per_epoch
    assert torch.equal(loss["full"][:first], loss["c"][:first])
    assert (loss["full"][first:] - loss["c"][first:]).abs().min() > 1e-3


def _losses(run) -> torch.Tensor:
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    return torch.tensor([r["loss"] for r in rows if "loss" in r and "val_add" not in r], dtype=torch.float64)
