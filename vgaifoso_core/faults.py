"""Faults that stop a run with a checkpoint, as opposed to those an engine rides out.

Ray restarts a dead rollout worker and the coordinator asks the new one again (services/coordinator.py);
the learners and the embedded store's actor hold their state only in memory, so a new process of one
would start from nothing. When such an actor dies, or the replay store refuses an iteration's records
(a Redis server out of memory), the engine raises `EngineFault`, and the trainer stops the run with a
checkpoint and one line (`RunStopped`; `vgaifoso` exits 3) that says which iteration `--resume` continues from.
"""

from __future__ import annotations


class EngineFault(RuntimeError):
    """A part of the engine that cannot be restarted failed mid-iteration: a Ray actor that holds state
    only in its memory died, or the replay store refused the iteration's records. `state_intact`: it
    failed before any learner changed, so the learners hold the last completed iteration's state and
    a checkpoint of it is good; otherwise only the last periodic checkpoint is."""

    def __init__(self, reason: str, state_intact: bool):
        super().__init__(reason)
        self.state_intact = state_intact


class RunStopped(RuntimeError):
    """The run stopped on an `EngineFault`, leaving a checkpoint that `--resume` continues from."""
