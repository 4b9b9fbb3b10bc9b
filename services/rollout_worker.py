"""A rollout worker: K envs stepped with the newest policy it was sent, records written to the store.

The plain class runs the core's `RolloutCollector` (which keeps frames in a small local FIFO to pair
them with their states) and turns each step into a `StepRecord` keyed by (episode_id, t), written to
the replay store in one pipelined put per collection. The Ray actor in `services/actors.py` is a
thin wrapper around it. What goes back to the coordinator is the PPO part of the batch and the
record keys of each transition: never the env's reward (only finished episodes' true returns,
for monitoring).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from vgaifoso_core.config import TrainConfig
from vgaifoso_core.envs import PairedEnv
from vgaifoso_core.ppo import Policy, PolicyWeights
from vgaifoso_core.replay import PairedReplay
from vgaifoso_core.rollout import RolloutCollector
from vgaifoso_core.seeding import seed_everything

from .replay.records import StepRecord
from .replay.store import Key, ReplayStore


@dataclass
class WorkerBatch:
    """One worker's share of an iteration, [T, K] arrays (K envs), plus record keys per transition."""

    worker_id: int
    policy_version: int
    states: np.ndarray
    next_states: np.ndarray
    actions: np.ndarray
    log_probs: np.ndarray
    values: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    time_index: np.ndarray  # [T, K] steps into the episode at s_{t+1}
    keys_t: list[Key] | None  # [T*K] row-major (t, k): the record showing s_t (visual algorithms)
    keys_t1: list[Key] | None  # the record showing s_{t+1}
    keys_new: list[Key] | None = None  # the records this collection wrote, in frame order
    finished_episodes: list[tuple[float, int]] = field(default_factory=list)
    frames_rendered: int = 0
    render_seconds: float = 0.0
    collect_seconds: float = 0.0  # the whole collection in the worker: stepping, rendering, acting, the put
    records_written: int = 0
    store_retries: int = 0  # calls this worker's store client retried after a lost connection, so far
    last_seq: int = -1
    pid: int = field(default_factory=os.getpid)  # the process that collected it: a new one means a restart


class RolloutWorker:
    """Steps `cfg.env.num_envs` envs; writes (state, frame) records when the algorithm needs frames."""

    def __init__(self, worker_id: int, cfg: TrainConfig, store: ReplayStore | None, run_id: str, seed: int):
        seed_everything(seed, cfg.torch_threads)
        self.worker_id = worker_id
        self.cfg = cfg
        self.run_id = run_id
        self.store = store if cfg.is_visual else None
        envs = [PairedEnv(cfg.env, seed=seed + i, render=cfg.is_visual) for i in range(cfg.env.num_envs)]
        # Frames wait here only until the collection is written out: twice a batch always fits.
        self._local = PairedReplay(2 * cfg.ppo.rollout_steps * cfg.env.num_envs + 2 * cfg.env.num_envs,
                                   envs[0].frame_shape, envs[0].state_dim) if cfg.is_visual else None
        self.collector = RolloutCollector(envs, self._local, seed=seed)
        self.policy = Policy(envs[0].state_dim, envs[0].action_dim, cfg.ppo)
        self.generator = torch.Generator().manual_seed(seed)
        # Episode ids carry the seq of their reset record, so a restarted worker never reuses one;
        # the seq continues from what the store already holds of this worker (a retried put is a no-op).
        self._episode_name = [""] * len(envs)
        self._key_of_frame: dict[int, Key] = {}  # local frame index -> its record's key, once written
        last = self.store.latest_seq(worker_id) if self.store is not None else None
        self._seq = -1 if last is None else last
        self.stale_weights_dropped = 0

    @property
    def env_spaces(self) -> tuple[int, int]:
        return self.collector.state_dim, self.collector.action_dim

    def set_weights(self, weights: PolicyWeights) -> bool:
        """Adopt weights newer than the ones held (`Policy.load_weights` decides); stale ones are counted."""
        adopted = self.policy.load_weights(weights)
        self.stale_weights_dropped += not adopted
        return adopted

    def collect(self, steps: int, weights: PolicyWeights | None = None) -> WorkerBatch:
        start = time.perf_counter()
        if weights is not None:
            self.set_weights(weights)
        rollout = self.collector.collect(self.policy, steps, self.generator)
        b = rollout.batch
        n_envs = b.states.shape[1]
        keys_t: list[Key] | None = None
        keys_t1: list[Key] | None = None
        keys_new: list[Key] | None = None
        written = 0
        if self._local is not None:
            keys_t, keys_t1, records = self._records(rollout, n_envs)
            keys_new = [r.key for r in records]
            written = self.store.put(records) if records else 0
        return WorkerBatch(
            worker_id=self.worker_id, policy_version=self.policy.version,
            states=b.states, next_states=b.next_states, actions=b.actions, log_probs=b.log_probs, values=b.values,
            terminated=b.terminated, truncated=b.truncated,
            time_index=rollout.transitions.time_index.reshape(steps, n_envs),
            keys_t=keys_t, keys_t1=keys_t1, keys_new=keys_new, finished_episodes=rollout.finished_episodes,
            frames_rendered=rollout.frames_rendered, render_seconds=rollout.render_seconds,
            records_written=written, store_retries=self.store.retries if self.store is not None else 0,
            last_seq=self._seq, collect_seconds=time.perf_counter() - start,
        )

    def _records(self, rollout, n_envs: int) -> tuple[list[Key], list[Key], list[StepRecord]]:
        """Every frame new in the local FIFO becomes one record, in frame order: the order the serial
        engine's replay holds them in, so a store samples the same records from the same uniforms.
        Reset frames are written as t = 0, also those of episodes that start at the batch's end."""
        b, tr = rollout.batch, rollout.transitions
        steps = b.states.shape[0]
        frame_t = tr.frame_t.reshape(steps, n_envs)
        frame_t1 = tr.frame_t1.reshape(steps, n_envs)
        time_index = tr.time_index.reshape(steps, n_envs)
        new: dict[int, tuple[int, int, np.ndarray, tuple[int, int] | None]] = {}  # frame -> (env, t, state, step)
        for t in range(steps):
            for k in range(n_envs):
                if time_index[t, k] == 1:
                    new.setdefault(int(frame_t[t, k]), (k, 0, b.states[t, k], None))
                new[int(frame_t1[t, k])] = (k, int(time_index[t, k]), b.next_states[t, k], (t, k))
        for k, frame, state in self.collector.episode_starts():
            new.setdefault(frame, (k, 0, state, None))
        records: list[StepRecord] = []
        version = self.policy.version
        for frame in sorted(f for f in new if f not in self._key_of_frame):
            k, t, state, step = new[frame]
            self._seq += 1
            if t == 0:
                self._episode_name[k] = f"w{self.worker_id}e{k}s{self._seq}"
            key = self._key_of_frame[frame] = (self._episode_name[k], t)
            acted = {"action": None, "log_prob": None, "value": None, "terminated": False, "truncated": False} \
                if step is None else {
                "action": b.actions[step].astype(np.float32), "log_prob": float(b.log_probs[step]),
                "value": float(b.values[step]), "terminated": bool(b.terminated[step]),
                "truncated": bool(b.truncated[step])}
            records.append(StepRecord(
                run_id=self.run_id, worker_id=self.worker_id, seq=self._seq, episode_id=key[0], t=t, state=state,
                frame=self._local.frames.frames(np.array([frame]))[0], policy_version=version, **acted))
        keys_t = [self._key_of_frame[int(f)] for f in frame_t.reshape(-1)]
        keys_t1 = [self._key_of_frame[int(f)] for f in frame_t1.reshape(-1)]
        oldest = self._local.frames.oldest  # forget frames the local FIFO no longer holds
        self._key_of_frame = {f: key for f, key in self._key_of_frame.items() if f >= oldest}
        return keys_t, keys_t1, records

    def close(self) -> None:
        self.collector.close()
