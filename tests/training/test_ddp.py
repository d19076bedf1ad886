"""DDP through a real torchrun (2 CPU processes, gloo): rank 0's run equals a 1-process run.

Each rank takes half of every global batch and DDP averages the gradients, so the losses of every
step equal the 1-process run's (the ranks' shards are disjoint halves of the same samples) and the
parameters agree. Not bit-exactly: Adam's g / sqrt(v) turns the last-bit differences of an
all-reduced sum into O(lr) steps for the few weights whose gradient is ~0, hence the fraction test.
"""

import json
import os
import subprocess
import sys

import torch

from training.checkpoint import load_checkpoint
from training.config import resolve
from training.trainer import Trainer

from .fixtures import make_tiny_dataset


def test_torchrun_two_ranks_match_single_process(tmp_path):
    data = make_tiny_dataset(tmp_path / "data", n_frames=4)
    run = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--standalone"]
    cmd += ["-m", "polar6d", "pretrain", "--data", str(data), "--out", str(run), "--preset", "tiny"]
    cmd += ["--batch-size", "4", "--max-steps", "3", "--device", "cpu", "--threads", "1", "--no-progress"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=240, env=env)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    ddp = load_checkpoint(run / "checkpoints" / "last.pt")
    assert ddp["step"] == 3
    ddp_loss = [
        json.loads(x)["loss"] for x in (run / "metrics.jsonl").read_text().splitlines() if '"loss"' in x
    ]
    assert len(ddp_loss) == 3  # rank 0 alone logs

    cfg = resolve(
        "tiny", {"train.batch_size": 4, "train.max_steps": 3, "train.device": "cpu", "train.threads": 1}
    )
    single = Trainer(cfg, data, tmp_path / "single", progress=False)
    single.fit()
    ref = single.model.state_dict()
    init = Trainer(cfg, data, tmp_path / "init", progress=False).model.state_dict()
    moved = max((ref[k] - init[k]).abs().max().item() for k in ref if ref[k].is_floating_point())
    diff = torch.cat([(ddp["model"][k] - ref[k]).abs().flatten() for k in ref if ref[k].is_floating_point()])
    assert moved > 1e-3  # training changed the weights, so agreement is not trivial
    one_loss = [
        json.loads(x)["loss"] for x in (tmp_path / "single" / "metrics.jsonl").read_text().splitlines()
    ]
    torch.testing.assert_close(torch.tensor(ddp_loss), torch.tensor(one_loss[:3]), rtol=1e-4, atol=0)
    assert (
        abs(ddp_loss[1] - ddp_loss[0]) > 1e-2
    )  # the steps changed the loss: step 2-3 agreement is informative
    assert diff.median().item() < 1e-5 and (diff > 1e-5).float().mean().item() < 0.01
    assert ddp["epoch"] == single.epoch and ddp["epoch_step"] == single.epoch_step
