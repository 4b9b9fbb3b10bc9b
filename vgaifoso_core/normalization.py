"""Running statistics for observation and reward normalization, saved with the weights."""

from __future__ import annotations

import numpy as np


class RunningMeanStd:
    """Mean and variance over everything seen so far (parallel-merge form, so batches of any size)."""

    def __init__(self, shape: tuple[int, ...] = (), epsilon: float = 1e-4):
        self.mean = np.zeros(shape, dtype=np.float64)
        self.var = np.ones(shape, dtype=np.float64)
        self.count = float(epsilon)

    def update(self, batch: np.ndarray) -> None:
        batch = np.asarray(batch, dtype=np.float64)
        if batch.shape[0] == 0:
            return
        b_mean, b_var, b_count = batch.mean(axis=0), batch.var(axis=0), batch.shape[0]
        delta = b_mean - self.mean
        total = self.count + b_count
        self.mean = self.mean + delta * b_count / total
        m2 = self.var * self.count + b_var * b_count + delta**2 * self.count * b_count / total
        self.var = m2 / total
        self.count = total

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(self.var + 1e-8)

    def normalize(self, x: np.ndarray, clip: float | None = None) -> np.ndarray:
        out = (np.asarray(x, dtype=np.float64) - self.mean) / self.std
        return np.clip(out, -clip, clip) if clip else out

    def denormalize(self, z: np.ndarray) -> np.ndarray:
        return np.asarray(z, dtype=np.float64) * self.std + self.mean

    def state_dict(self) -> dict[str, np.ndarray]:
        return {"mean": self.mean.copy(), "var": self.var.copy(), "count": np.array(self.count)}

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        self.mean = np.asarray(state["mean"], dtype=np.float64).copy()
        self.var = np.asarray(state["var"], dtype=np.float64).copy()
        self.count = float(np.asarray(state["count"]).reshape(()))


class ReturnScaler:
    """Scales rewards by the running std of the discounted return (the reward half of CleanRL's wrappers).

    Kept per env so episodes of different envs in a batch do not mix their running returns.
    """

    def __init__(self, num_envs: int, gamma: float):
        self.gamma = gamma
        self.rms = RunningMeanStd(())
        self._ret = np.zeros(num_envs, dtype=np.float64)

    def scale(self, rewards: np.ndarray, episode_ended: np.ndarray) -> np.ndarray:
        """Scale a [T, N] block of rewards in time order, updating the statistics as it goes."""
        rewards = np.asarray(rewards, dtype=np.float64)
        seen = np.zeros_like(rewards)
        for t in range(rewards.shape[0]):
            self._ret = self._ret * self.gamma + rewards[t]
            seen[t] = self._ret
            self._ret = np.where(episode_ended[t], 0.0, self._ret)
        self.rms.update(seen.reshape(-1))
        return rewards / self.rms.std

    def state_dict(self) -> dict[str, np.ndarray]:
        return {**{f"rms.{k}": v for k, v in self.rms.state_dict().items()}, "ret": self._ret.copy()}

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        self.rms.load_state_dict({k[4:]: v for k, v in state.items() if k.startswith("rms.")})
        self._ret = np.asarray(state["ret"], dtype=np.float64).copy()
