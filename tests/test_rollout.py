"""The collector: frames in the replay rebuild exactly the stacks each env saw, whatever the interleaving."""

import numpy as np
import torch

from vgaifoso_core.config import EnvConfig, PPOConfig
from vgaifoso_core.envs import PairedEnv
from vgaifoso_core.ppo import Policy
from vgaifoso_core.replay import PairedReplay
from vgaifoso_core.rollout import RolloutCollector


class StackRecorder(PairedEnv):
    """A real PairedEnv that also keeps the stack it holds after each step (its own deque)."""

    def step(self, action):
        step = super().step(action)
        self.seen.append(self.stack().copy())
        return step


def test_replay_stacks_match_each_envs_own_stacks():
    cfg = EnvConfig(num_envs=3)
    envs = [StackRecorder(cfg, seed=i) for i in range(3)]
    for e in envs:
        e.seen = []
    replay = PairedReplay(5000, envs[0].frame_shape, envs[0].state_dim)
    collector = RolloutCollector(envs, replay, seed=0)
    policy = Policy(envs[0].state_dim, envs[0].action_dim, PPOConfig())
    rollout = collector.collect(policy, 60, torch.Generator().manual_seed(0))  # episodes end and restart inside
    assert rollout.finished_episodes, "the test needs episode ends inside the rollout"
    frame_t1 = rollout.transitions.frame_t1.reshape(60, 3)
    for i, env in enumerate(envs):
        rebuilt = replay.stacks(frame_t1[:, i], 3)
        assert np.array_equal(rebuilt, np.stack(env.seen)), f"env {i}"
        # the frames really differ between envs (the comparison above could not pass by accident)
    assert not np.array_equal(envs[0].seen[5], envs[1].seen[5])
    states = replay.states(frame_t1.reshape(-1))
    np.testing.assert_array_equal(states, rollout.transitions.next_states)
    collector.close()
