"""Learner divergence: an update that meets a NaN or inf is undone and counted, never applied.

A single bad minibatch (an exploding discriminator logit, a reward of inf) would otherwise write
NaN into the weights, the optimizer moments and the normalizers, and every later update would
inherit it. Each learner takes a snapshot of its whole state before an update; a non-finite loss
or gradient raises `NonFiniteUpdate` inside it, and `undo_on_divergence` restores the snapshot.
The trainer stops the run after `max_consecutive_skipped_updates` iterations in a row with a
skipped update (`TrainingDiverged`), after checkpointing the state, which is then the last good one.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from typing import TYPE_CHECKING, Protocol

if TYPE_CHECKING:
    import torch
# torch is imported by the checks themselves, whose learners have it loaded already: the command line
# imports this module for TrainingDiverged, and its refusals of bad input should not wait for torch.


class NonFiniteUpdate(FloatingPointError):
    """A loss or gradient of the running update is NaN or inf."""


class TrainingDiverged(RuntimeError):
    """Too many consecutive iterations had to skip an update; the run stops with a good checkpoint."""


class Stateful(Protocol):
    def state_dict(self) -> dict: ...
    def load_state_dict(self, state: dict) -> None: ...


SKIPPED = "update_skipped"
"""Metrics key (after the learner's prefix) set to 1.0 when an update was undone."""


def check_finite(what: str, *values: torch.Tensor) -> None:
    """Raise NonFiniteUpdate naming `what` if any of the scalar tensors is NaN or inf."""
    import torch

    for value in values:
        if not torch.isfinite(value).all():
            raise NonFiniteUpdate(f"{what} is not finite ({value.detach().float().cpu().flatten()[:1].item()})")


def gradient_norm(parameters) -> torch.Tensor:
    """Global L2 norm of the parameters' gradients (inf/NaN if any gradient is), without clipping."""
    import torch

    grads = [p.grad.detach().flatten() for p in parameters if p.grad is not None]
    return torch.linalg.vector_norm(torch.cat(grads)) if grads else torch.zeros(())


def undo_on_divergence(learner: Stateful, update: Callable[[], dict[str, float]]) -> dict[str, float]:
    """Run `update()`; if it raises NonFiniteUpdate, put `learner` back as it was before and return
    {SKIPPED: 1.0, "skip_reason": ...} instead of its metrics (no partial update survives)."""
    saved = copy.deepcopy(learner.state_dict())
    try:
        return update()
    except NonFiniteUpdate as err:
        learner.load_state_dict(saved)
        return {SKIPPED: 1.0, "skip_reason": str(err)}
