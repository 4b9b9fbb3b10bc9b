"""Soft Actor-Critic (Haarnoja et al. 2018, with automatic temperature) for experts on the true reward.

Conventions:
- The actor works in "unit" action space [-1, 1]^A: a = tanh(u), u ~ N(mean, std). The replay
  buffer and the critics see unit actions; `SACActor.to_env` scales them to the env's bounds
  (low + (a + 1) / 2 * (high - low)). Log-probabilities are densities of the unit action, so the
  default target entropy -action_dim is in the same units for every env.
- Bootstrapping is cut only where the task ended the episode (`terminated`); a time-limit
  truncation keeps it, since the state after it still has a future.
- The losses are pure functions returning (loss, metrics), tested in closed form (tests/test_sac.py).

The two critics are one module whose weights carry a leading critic axis, so both run as one
batched matmul per layer; with one torch thread this is about as fast as two separate MLPs but
halves the Python and dispatch overhead. Adam runs fused (about 2x faster than the default on CPU).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from vgaifoso_core.config import SACConfig

LOG_2 = math.log(2.0)
LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)

# ----------------------------------------------------------------------------------------------
# Pure functions: log-probability and losses


def squashed_gaussian_log_prob(mean: torch.Tensor, log_std: torch.Tensor, pre_tanh: torch.Tensor) -> torch.Tensor:
    """log pi(a) of a = tanh(u), u ~ N(mean, exp(log_std)) per dimension, summed over the last axis.

    log pi(a) = sum_i [log N(u_i; mean_i, std_i) - log(1 - tanh(u_i)^2)], with the tanh term written
    as 2 * (log 2 - u - softplus(-2u)), which stays finite where tanh(u) rounds to +-1.
    Shapes: [B, A] in, [B] out.
    """
    z = (pre_tanh - mean) * torch.exp(-log_std)
    gaussian = -0.5 * z.pow(2) - log_std - LOG_SQRT_2PI
    log_det = 2.0 * (LOG_2 - pre_tanh - nn.functional.softplus(-2.0 * pre_tanh))
    return (gaussian - log_det).sum(-1)


def critic_target(
    rewards: torch.Tensor,
    terminated: torch.Tensor,
    next_q: torch.Tensor,
    next_log_prob: torch.Tensor,
    alpha: torch.Tensor | float,
    gamma: float,
) -> torch.Tensor:
    """y = r + gamma * (1 - terminated) * (min_k Q'_k(s', a') - alpha * log pi(a'|s')), a' ~ pi(.|s').

    rewards, terminated (1.0 where the task ended the episode, else 0.0), next_log_prob: [B];
    next_q: [K, B] from the K target critics. Returns [B], with no gradient.
    """
    assert next_q.dim() == 2 and next_q.shape[1] == rewards.shape[0], f"next_q must be [K, B], got {tuple(next_q.shape)}"
    soft_value = next_q.min(dim=0).values - alpha * next_log_prob
    return (rewards + gamma * (1.0 - terminated) * soft_value).detach()


def critic_loss(q: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
    """Sum over the K critics of the mean squared TD error; q [K, B], target [B]."""
    assert q.dim() == 2 and q.shape[1] == target.shape[0], f"q must be [K, B], got {tuple(q.shape)}"
    per_critic = (q - target.unsqueeze(0)).pow(2).mean(dim=1)
    loss = per_critic.sum()
    return loss, {"critic_loss": loss.item(), "q_mean": q.mean().item()}


def actor_loss(log_prob: torch.Tensor, q: torch.Tensor, alpha: torch.Tensor | float) -> tuple[torch.Tensor, dict[str, float]]:
    """E[alpha * log pi(a|s) - min_k Q_k(s, a)], a ~ pi(.|s) reparameterized; log_prob [B], q [K, B]."""
    loss = (alpha * log_prob - q.min(dim=0).values).mean()
    return loss, {"actor_loss": loss.item()}


def temperature_loss(log_alpha: torch.Tensor, log_prob: torch.Tensor, target_entropy: float) -> tuple[torch.Tensor, dict[str, float]]:
    """-E[log_alpha * (log pi(a|s) + target_entropy)]: its gradient in log_alpha is entropy - target,
    so descent raises alpha while the policy's entropy (-E[log pi]) is below the target."""
    loss = -(log_alpha * (log_prob.detach() + target_entropy)).mean()
    return loss, {"temperature_loss": loss.item(), "entropy": -log_prob.mean().item()}


# ----------------------------------------------------------------------------------------------
# Networks


def _relu_mlp(in_dim: int, hidden: tuple[int, ...], out_dim: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    last = in_dim
    for width in hidden:
        layers += [nn.Linear(last, width), nn.ReLU()]
        last = width
    layers.append(nn.Linear(last, out_dim))
    return nn.Sequential(*layers)


class SACActor(nn.Module):
    """Tanh-squashed Gaussian policy with a state-dependent, clamped log-std; acts on numpy states.

    Needs no observation normalizer: it reads raw states.
    """

    def __init__(self, state_dim: int, action_dim: int, action_low: np.ndarray, action_high: np.ndarray,
                 hidden_sizes: tuple[int, ...] = (256, 256), log_std_min: float = -20.0, log_std_max: float = 2.0):
        super().__init__()
        low = np.asarray(action_low, dtype=np.float64).reshape(-1)
        high = np.asarray(action_high, dtype=np.float64).reshape(-1)
        if low.shape != (action_dim,) or high.shape != (action_dim,):
            raise ValueError(f"action bounds must have {action_dim} values, got {low.shape} and {high.shape}")
        if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high)) and np.all(high > low)):
            raise ValueError(f"SAC needs finite action bounds with high > low, got low={low} high={high}")
        self.state_dim, self.action_dim = state_dim, action_dim
        self.hidden_sizes = tuple(hidden_sizes)
        self.log_std_min, self.log_std_max = float(log_std_min), float(log_std_max)
        self._low, self._high = low, high
        self._scale, self._bias = (high - low) / 2.0, (high + low) / 2.0
        self.body = _relu_mlp(state_dim, self.hidden_sizes, 2 * action_dim)  # outputs [mean, log_std]

    def forward(self, states: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(mean, clamped log_std) of the pre-tanh Gaussian, each [B, A]."""
        mean, log_std = self.body(states).chunk(2, dim=-1)
        return mean, log_std.clamp(self.log_std_min, self.log_std_max)

    def sample(self, states: torch.Tensor, generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(unit action [B, A], log pi [B]), reparameterized so gradients reach the actor."""
        mean, log_std = self(states)
        noise = torch.randn(mean.shape, generator=generator, dtype=mean.dtype, device=mean.device)
        pre_tanh = mean + log_std.exp() * noise
        return torch.tanh(pre_tanh), squashed_gaussian_log_prob(mean, log_std, pre_tanh)

    def to_env(self, unit_action: np.ndarray) -> np.ndarray:
        """Unit action(s) in [-1, 1] -> the env's bounds (float64)."""
        return self._bias + self._scale * np.asarray(unit_action, dtype=np.float64)

    @torch.no_grad()
    def explore(self, state: np.ndarray, generator: torch.Generator | None = None) -> np.ndarray:
        """A sampled unit action [A] (float64) for one state: what the replay buffer stores."""
        obs = torch.as_tensor(np.asarray(state, dtype=np.float32).reshape(1, -1))
        return self.sample(obs, generator)[0][0].numpy().astype(np.float64)

    @torch.no_grad()
    def deterministic_action(self, state: np.ndarray) -> np.ndarray:
        """tanh(mean) scaled to the env's bounds, for one state [state_dim] -> [A] float64."""
        obs = torch.as_tensor(np.asarray(state, dtype=np.float32).reshape(1, -1))
        mean = self.body(obs)[0, : self.action_dim]
        return self.to_env(torch.tanh(mean).numpy())

    def to_tree(self) -> dict:
        """A pickle-free checkpoint tree (see checkpoint.py) that `from_tree` rebuilds."""
        return {
            "algorithm": "sac", "network": {k: v.detach().clone() for k, v in self.state_dict().items()},
            "state_dim": self.state_dim, "action_dim": self.action_dim, "hidden_sizes": list(self.hidden_sizes),
            "action_low": self._low.copy(), "action_high": self._high.copy(),
            "log_std_min": self.log_std_min, "log_std_max": self.log_std_max,
        }

    @classmethod
    def from_tree(cls, tree: dict) -> SACActor:
        actor = cls(int(tree["state_dim"]), int(tree["action_dim"]), tree["action_low"], tree["action_high"],
                    tuple(tree["hidden_sizes"]), float(tree["log_std_min"]), float(tree["log_std_max"]))
        actor.load_state_dict(tree["network"])
        return actor


class EnsembleQ(nn.Module):
    """K independent Q MLPs on (s, a), run as one batched matmul per layer; outputs [K, B].

    Each critic is initialized like `nn.Linear` (uniform in +-1/sqrt(fan_in)).
    """

    def __init__(self, state_dim: int, action_dim: int, hidden_sizes: tuple[int, ...] = (256, 256), num_critics: int = 2):
        super().__init__()
        dims = [state_dim + action_dim, *hidden_sizes, 1]
        self.num_critics = num_critics
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for d_in, d_out in zip(dims[:-1], dims[1:]):
            bound = 1.0 / math.sqrt(d_in)
            self.weights.append(nn.Parameter(torch.empty(num_critics, d_in, d_out).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(torch.empty(num_critics, 1, d_out).uniform_(-bound, bound)))

    def forward(self, states: torch.Tensor, unit_actions: torch.Tensor) -> torch.Tensor:
        x = torch.cat([states, unit_actions], dim=-1)
        x = x.unsqueeze(0).expand(self.num_critics, *x.shape)
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            x = torch.baddbmm(b, x, w)
            if i < last:
                x = torch.relu(x)
        return x.squeeze(-1)


# ----------------------------------------------------------------------------------------------
# Replay buffer


@dataclass(frozen=True)
class SACBatch:
    """Transitions as float32 tensors."""

    states: torch.Tensor  # [B, state_dim] s
    actions: torch.Tensor  # [B, action_dim] unit actions in [-1, 1]
    rewards: torch.Tensor  # [B] r(s, a)
    next_states: torch.Tensor  # [B, state_dim] s' (the true final state where an episode ended)
    terminated: torch.Tensor  # [B] 1.0 where the task ended the episode at s' (never for time limits)


class ReplayBuffer:
    """A ring buffer of (s, a, r, s', terminated) in numpy; the oldest transitions are overwritten."""

    def __init__(self, capacity: int, state_dim: int, action_dim: int):
        if capacity < 1:
            raise ValueError(f"replay capacity must be positive, got {capacity}")
        self.capacity = capacity
        self.states = np.zeros((capacity, state_dim), dtype=np.float32)
        self.actions = np.zeros((capacity, action_dim), dtype=np.float32)
        self.rewards = np.zeros(capacity, dtype=np.float32)
        self.next_states = np.zeros((capacity, state_dim), dtype=np.float32)
        self.terminated = np.zeros(capacity, dtype=np.float32)
        self.added = 0  # transitions ever added; the next one goes to added % capacity

    def __len__(self) -> int:
        return min(self.added, self.capacity)

    def add(self, state: np.ndarray, unit_action: np.ndarray, reward: float, next_state: np.ndarray, terminated: bool) -> None:
        i = self.added % self.capacity
        self.states[i] = state
        self.actions[i] = unit_action
        self.rewards[i] = reward
        self.next_states[i] = next_state
        self.terminated[i] = float(terminated)
        self.added += 1

    def sample(self, batch_size: int, rng: np.random.Generator) -> SACBatch:
        """batch_size transitions drawn uniformly, with replacement."""
        if len(self) == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        idx = rng.integers(0, len(self), size=batch_size)
        t = torch.from_numpy
        return SACBatch(t(self.states[idx]), t(self.actions[idx]), t(self.rewards[idx]),
                        t(self.next_states[idx]), t(self.terminated[idx]))


# ----------------------------------------------------------------------------------------------
# Learner


class SACLearner:
    """Twin critics with Polyak-averaged targets, the actor, and the temperature; one `update` per batch.

    It sees only batches, never the buffer. Initialization draws from torch's global RNG (seed it first);
    the actor's sampling noise draws from `generator`, seeded by `seed`.
    """

    def __init__(self, state_dim: int, action_dim: int, action_low: np.ndarray, action_high: np.ndarray,
                 cfg: SACConfig, seed: int = 0):
        self.cfg = cfg
        self.actor = SACActor(state_dim, action_dim, action_low, action_high, cfg.hidden_sizes,
                              cfg.log_std_min, cfg.log_std_max)
        self.critic = EnsembleQ(state_dim, action_dim, cfg.hidden_sizes)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.log_alpha = torch.tensor(math.log(cfg.initial_alpha), requires_grad=True)
        self.target_entropy = float(-action_dim if cfg.target_entropy is None else cfg.target_entropy)
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=cfg.actor_learning_rate, fused=True)
        self.critic_optimizer = torch.optim.Adam(self.critic.parameters(), lr=cfg.critic_learning_rate, fused=True)
        self.alpha_optimizer = torch.optim.Adam([self.log_alpha], lr=cfg.alpha_learning_rate)
        self.generator = torch.Generator().manual_seed(seed)
        self._critic_params = list(self.critic.parameters())
        self._target_params = list(self.critic_target.parameters())
        self.updates = 0
        self._actor_metrics: dict[str, float] = {}

    @property
    def alpha(self) -> float:
        return self.log_alpha.exp().item()

    def explore(self, state: np.ndarray) -> np.ndarray:
        """A sampled unit action for one state, from the learner's seeded generator."""
        return self.actor.explore(state, self.generator)

    def update(self, batch: SACBatch) -> dict[str, float]:
        """One critic update, then (every cfg.actor_update_every) an actor and a temperature update,
        then the Polyak step of the target critics."""
        cfg = self.cfg
        alpha = self.log_alpha.detach().exp()
        with torch.no_grad():
            next_actions, next_log_prob = self.actor.sample(batch.next_states, self.generator)
            next_q = self.critic_target(batch.next_states, next_actions)
            target = critic_target(batch.rewards, batch.terminated, next_q, next_log_prob, alpha, cfg.gamma)
        q = self.critic(batch.states, batch.actions)
        c_loss, metrics = critic_loss(q, target)
        self.critic_optimizer.zero_grad(set_to_none=True)
        c_loss.backward()
        self.critic_optimizer.step()

        if self.updates % cfg.actor_update_every == 0:
            for p in self._critic_params:  # gradients flow through the critics to the action only
                p.requires_grad_(False)
            actions, log_prob = self.actor.sample(batch.states, self.generator)
            a_loss, self._actor_metrics = actor_loss(log_prob, self.critic(batch.states, actions), alpha)
            self.actor_optimizer.zero_grad(set_to_none=True)
            a_loss.backward()
            self.actor_optimizer.step()
            for p in self._critic_params:
                p.requires_grad_(True)
            t_loss, t_metrics = temperature_loss(self.log_alpha, log_prob, self.target_entropy)
            self.alpha_optimizer.zero_grad(set_to_none=True)
            t_loss.backward()
            self.alpha_optimizer.step()
            self._actor_metrics.update(t_metrics)

        with torch.no_grad():
            torch._foreach_lerp_(self._target_params, self._critic_params, cfg.tau)
        self.updates += 1
        if not math.isfinite(metrics["critic_loss"]):
            raise FloatingPointError(f"SAC critic loss is not finite ({metrics['critic_loss']}) at update {self.updates}")
        return {**metrics, **self._actor_metrics, "alpha": alpha.item()}

    def actor_weights(self) -> dict[str, torch.Tensor]:
        return {k: v.detach().clone() for k, v in self.actor.state_dict().items()}
