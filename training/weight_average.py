"""Weight averages of a training run: the uniform average of its final steps and the exponential blend.

``WeightAverage`` is stochastic weight averaging (Izmailov et al. 2018) at the run's own learning
rate: the running mean of the model after each of the last ``round(fraction * total_steps)`` (at
least one) optimiser steps. At a constant lr the last step's weights carry the noise of its last
batches; their mean does not (a schedule that decays to 0 already ends on quiet steps, and the mean
then mixes in its noisier middle). ``finetune`` (``finetune.average_last``) and ``pretrain``
(``train.average_last``) both write it as ``checkpoints/average.pt``. ``blend_into`` is the
exponential moving average step (the mean teacher of ``finetune.ema_decay``) and the running mean's
update.
"""

from __future__ import annotations

import copy

import torch

__all__ = ["AVERAGE", "WeightAverage", "blend_into"]

AVERAGE = "average.pt"  # checkpoints/AVERAGE: the weight average of the final steps


@torch.no_grad()
def blend_into(dst: torch.nn.Module, src: torch.nn.Module, keep: float) -> None:
    """dst <- keep * dst + (1 - keep) * src for every floating tensor of the state (parameters and
    buffers); the others (counters) are copied."""
    for d, s in zip(dst.state_dict().values(), src.state_dict().values(), strict=True):
        if d.is_floating_point():
            d.mul_(keep).add_(s, alpha=1.0 - keep)
        else:
            d.copy_(s)


class WeightAverage:
    """The uniform average of ``model`` over the final ``fraction`` of a ``total_steps`` run.

    ``update(model, step)`` after each optimiser step (``step``: the 0-based index of the step just
    taken); steps from ``start`` on enter the mean. Its state (``state_dict``) goes into ``last.pt``
    so a resumed run writes the same average; an average begun for another run length restarts.
    """

    def __init__(self, model: torch.nn.Module, total_steps: int, fraction: float):
        if not 0 < fraction <= 1:
            raise ValueError(f"average fraction: expected 0 < fraction <= 1, got {fraction}")
        self.start = total_steps - max(1, round(fraction * total_steps))
        self.module = copy.deepcopy(model).eval().requires_grad_(False)
        self.n = 0

    def update(self, model: torch.nn.Module, step: int) -> None:
        if step >= self.start:
            self.n += 1  # the running mean of the n students so far
            blend_into(self.module, model, 1.0 - 1.0 / self.n)

    def applied_to(self, state: dict) -> dict:
        """A run's checkpoint ``state`` with the average as its model: what ``average.pt`` holds."""
        return state | {"model": self.module.state_dict()}

    def state_dict(self) -> dict:
        return {"average": self.module.state_dict(), "n_averaged": self.n, "average_from": self.start}

    def load_state_dict(self, state: dict) -> None:
        """Continue the average of a checkpoint's state; one begun for another run length (another
        ``average_from``) or absent restarts at the next averaged step."""
        if state.get("average_from") == self.start and "average" in state:
            self.module.load_state_dict(state["average"])
            self.n = int(state["n_averaged"])
