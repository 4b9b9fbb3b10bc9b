"""Returns and advantages: pure numpy functions, each tested against a hand-computed answer."""

from __future__ import annotations

import numpy as np


def gae(
    rewards: np.ndarray,
    values: np.ndarray,
    next_values: np.ndarray,
    terminated: np.ndarray,
    episode_ended: np.ndarray,
    gamma: float,
    lam: float,
    terminal_value: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Generalized advantage estimation over a [T, N] rollout; returns (advantages, value targets).

    next_values[t] is V(s_{t+1}) of the *true* next state, the final state when an episode ended at t
    (not the state the env was reset to). `terminated` replaces bootstrapping with `terminal_value`
    (0: the future is worth nothing; an absorbing state's value otherwise); `episode_ended`
    (terminated or truncated) cuts the recursion across episodes, while a truncated step still
    bootstraps from its final state's value.
    """
    rewards = np.asarray(rewards, dtype=np.float64)
    t_len = rewards.shape[0]
    is_terminal = np.asarray(terminated, dtype=np.float64)
    continues = 1.0 - np.asarray(episode_ended, dtype=np.float64)
    deltas = rewards + gamma * (next_values * (1.0 - is_terminal) + terminal_value * is_terminal) - values
    adv = np.zeros_like(rewards)
    running = np.zeros(rewards.shape[1:], dtype=np.float64)
    for t in range(t_len - 1, -1, -1):
        running = deltas[t] + gamma * lam * continues[t] * running
        adv[t] = running
    return adv, adv + values


def absorbing_value(reward: float, gamma: float) -> float:
    """Value of an absorbing state that pays `reward` every step forever: reward / (1 - gamma)."""
    return float(reward) / (1.0 - gamma)


def discounted_returns(rewards: np.ndarray, episode_ended: np.ndarray, gamma: float) -> np.ndarray:
    """Discounted reward-to-go over a [T, N] rollout, restarting at episode ends (no bootstrap)."""
    rewards = np.asarray(rewards, dtype=np.float64)
    continues = 1.0 - np.asarray(episode_ended, dtype=np.float64)
    out = np.zeros_like(rewards)
    running = np.zeros(rewards.shape[1:], dtype=np.float64)
    for t in range(rewards.shape[0] - 1, -1, -1):
        running = rewards[t] + gamma * continues[t] * running
        out[t] = running
    return out


def normalized_return(mean_return: float, random_return: float, demonstrator_return: float) -> float:
    """(R - R_random) / (R_demonstrator - R_random): 0 is random play, 1 is the demonstrator."""
    span = demonstrator_return - random_return
    if abs(span) < 1e-8:
        raise ValueError(
            f"demonstrator return {demonstrator_return} equals the random return {random_return}: "
            "the normalized return is undefined; use a better demonstrator"
        )
    return float((mean_return - random_return) / span)
