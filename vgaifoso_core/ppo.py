"""PPO: the acting policy (what rollout workers hold) and the learner that updates it.

The observation normalizer is frozen while a batch is collected and updated after the batch is
learned from, so the log-probabilities recorded when acting are exactly those the update starts from.
Its statistics travel with the weights, so an evaluated or resumed policy sees the same inputs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .config import PPOConfig
from .losses import behaviour_weights, ppo_policy_loss, ppo_value_loss
from .divergence import check_finite, undo_on_divergence
from .networks import ActorCritic, numpy_to_tensor
from .normalization import ReturnScaler, RunningMeanStd
from .returns import absorbing_value, gae


@dataclass
class PolicyWeights:
    """What a learner broadcasts: network tensors, normalizer statistics and a version number."""

    version: int
    network: dict[str, torch.Tensor]
    obs_rms: dict[str, np.ndarray]


class Policy:
    """A Gaussian MLP policy with its observation normalizer; acts on numpy batches."""

    def __init__(self, state_dim: int, action_dim: int, cfg: PPOConfig, device: torch.device | str = "cpu"):
        self.cfg = cfg
        self.device = torch.device(device)
        self.net = ActorCritic(state_dim, action_dim, cfg.hidden_sizes, cfg.init_log_std).to(self.device)
        self.obs_rms = RunningMeanStd((state_dim,))
        self.version = 0

    def normalize(self, states: np.ndarray) -> torch.Tensor:
        z = self.obs_rms.normalize(states, clip=self.cfg.obs_clip)
        return torch.as_tensor(z, dtype=torch.float32, device=self.device)

    @torch.no_grad()
    def act(
        self, states: np.ndarray, generator: torch.Generator | None = None, deterministic: bool = False
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(actions, log-probs, values) for a [B, state_dim] batch; deterministic uses the mean action."""
        obs = self.normalize(states)
        dist = self.net.distribution(obs)
        actions = dist.mean if deterministic else self._perturbed(dist, 1.0, generator)
        log_prob = dist.log_prob(actions).sum(-1)
        value = self.net.value(obs)
        return actions.cpu().numpy().astype(np.float64), log_prob.cpu().numpy(), value.cpu().numpy()

    def deterministic_action(self, state: np.ndarray) -> np.ndarray:
        return self.act(np.asarray(state)[None], deterministic=True)[0][0]

    @torch.no_grad()
    def noisy_action(self, state: np.ndarray, noise_scale: float, generator: torch.Generator | None = None) -> np.ndarray:
        """mean + noise_scale * std * N(0, 1) for one state: 0 is the mean action, 1 the policy as it acts
        in training. In between says how much of a learned behaviour rests on its exploration noise."""
        dist = self.net.distribution(self.normalize(np.asarray(state)[None]))
        return self._perturbed(dist, noise_scale, generator)[0].cpu().numpy().astype(np.float64)

    def _perturbed(self, dist: torch.distributions.Normal, noise_scale: float,
                   generator: torch.Generator | None) -> torch.Tensor:
        """mean + noise_scale * std * N(0, 1): scale 1 is a sample of the policy itself."""
        noise = torch.randn(dist.mean.shape, generator=generator, device=self.device)
        return dist.mean + noise_scale * dist.stddev * noise

    def weights(self) -> PolicyWeights:
        return PolicyWeights(
            version=self.version,
            network={k: v.detach().cpu().clone() for k, v in self.net.state_dict().items()},
            obs_rms=self.obs_rms.state_dict(),
        )

    def load_weights(self, weights: PolicyWeights) -> bool:
        """Adopt newer weights; returns False (and keeps its own) when they are not newer."""
        if weights.version <= self.version and self.version != 0:
            return False
        self.net.load_state_dict(weights.network)
        self.obs_rms.load_state_dict(weights.obs_rms)
        self.version = weights.version
        return True


@dataclass
class PPOBatch:
    """One iteration's rollout, [T, N] leading dims. There is deliberately no reward field: rewards
    are computed by the imitation reward model and passed to `PPOLearner.update` separately."""

    states: np.ndarray  # [T, N, state_dim] s_t
    next_states: np.ndarray  # [T, N, state_dim] s_{t+1}, the true final state where an episode ended
    actions: np.ndarray  # [T, N, action_dim]
    log_probs: np.ndarray  # [T, N] under the acting policy
    values: np.ndarray  # [T, N] V(s_t) under the acting policy
    terminated: np.ndarray  # [T, N] bool
    truncated: np.ndarray  # [T, N] bool
    # The policy version that acted (the oldest, where several did); None: the learner's current one.
    policy_version: int | None = None

    @property
    def episode_ended(self) -> np.ndarray:
        return np.logical_or(self.terminated, self.truncated)


def annealed_learning_rate(base: float, progress: float) -> float:
    """PPO's linear annealing: `base` at progress 0, falling to 0 at the run's end (progress 1)."""
    return base * max(0.0, 1.0 - progress)


class PPOLearner:
    """Clipped PPO with GAE, value clipping, advantage normalization and linear lr annealing."""

    def __init__(self, state_dim: int, action_dim: int, cfg: PPOConfig, num_envs: int, device: torch.device | str = "cpu"):
        self.cfg = cfg
        self.policy = Policy(state_dim, action_dim, cfg, device)
        self.optimizer = torch.optim.Adam(self.policy.net.parameters(), lr=cfg.learning_rate, eps=1e-5)
        self.return_scaler = ReturnScaler(num_envs, cfg.gamma)
        self.updates = 0

    @property
    def device(self) -> torch.device:
        return self.policy.device

    def update(self, batch: PPOBatch, rewards: np.ndarray, progress: float, generator: torch.Generator | None = None,
               absorbing_reward: float | None = None) -> dict[str, float]:
        """One PPO iteration on `batch` with imitation `rewards` [T, N]; progress in [0, 1] anneals the lr.
        `absorbing_reward`: the reward of the absorbing state terminal steps lead to (None: termination
        is worth 0). Undone whole (weights, optimizer, normalizers, version) if a loss or gradient is
        not finite."""
        return undo_on_divergence(self, lambda: self._update(batch, rewards, progress, generator, absorbing_reward))

    def _update(self, batch: PPOBatch, rewards: np.ndarray, progress: float, generator: torch.Generator | None,
                absorbing_reward: float | None) -> dict[str, float]:
        cfg = self.cfg
        t_len, n_envs = rewards.shape
        if cfg.anneal_lr:
            for group in self.optimizer.param_groups:
                group["lr"] = annealed_learning_rate(cfg.learning_rate, progress)
        ended = batch.episode_ended
        scaled = self.return_scaler.scale(rewards, ended) if cfg.normalize_rewards else np.asarray(rewards, np.float64)
        terminal_value = 0.0
        if absorbing_reward is not None:  # scaled like every other reward
            std = self.return_scaler.rms.std if cfg.normalize_rewards else 1.0
            terminal_value = absorbing_value(absorbing_reward / std, cfg.gamma)
        with torch.no_grad():
            next_values = self.policy.net.value(self.policy.normalize(batch.next_states.reshape(t_len * n_envs, -1)))
        next_values = next_values.cpu().numpy().reshape(t_len, n_envs)

        dev = self.device
        flat = lambda a: numpy_to_tensor(a.reshape(t_len * n_envs, *a.shape[2:]), dev, torch.float32)  # noqa: E731
        obs = self.policy.normalize(batch.states.reshape(t_len * n_envs, -1))
        actions, old_logp, old_values = flat(batch.actions), flat(batch.log_probs), flat(batch.values)
        baseline, weight = batch.values, None  # V(s_t) that the advantages are measured from
        lag = 0 if batch.policy_version is None else self.policy.version - batch.policy_version
        if lag > 0 and cfg.lag_correction:  # acted by an older policy: start from this one (decoupled PPO)
            with torch.no_grad():
                proximal_logp, _, proximal_values = self.policy.net.evaluate(obs, actions)
            weight = behaviour_weights(proximal_logp, old_logp)
            old_logp, old_values = proximal_logp, proximal_values
            baseline = proximal_values.cpu().numpy().astype(np.float64).reshape(t_len, n_envs)
        advantages, targets = gae(scaled, baseline, next_values, batch.terminated, ended, cfg.gamma, cfg.gae_lambda,
                                  terminal_value)
        adv_all, targets_all = flat(advantages), flat(targets)

        size = t_len * n_envs
        mb = size // cfg.minibatches
        sums: dict[str, float] = {}
        count = 0
        stop = False
        for _ in range(cfg.epochs):
            order = torch.randperm(size, generator=generator).to(dev)
            for start in range(0, size - mb + 1, mb):
                idx = order[start : start + mb]
                logp, entropy, values = self.policy.net.evaluate(obs[idx], actions[idx])
                adv = adv_all[idx]
                if cfg.normalize_advantages and mb > 1:
                    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
                pg_loss, pg_metrics = ppo_policy_loss(logp, old_logp[idx], adv, cfg.clip_coef,
                                                      None if weight is None else weight[idx])
                v_loss = ppo_value_loss(values, old_values[idx], targets_all[idx], cfg.clip_coef if cfg.clip_value else None)
                ent = entropy.mean()
                loss = pg_loss - cfg.entropy_coef * ent + cfg.value_coef * v_loss
                check_finite("PPO loss", loss)
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                grad_norm = torch.nn.utils.clip_grad_norm_(self.policy.net.parameters(), cfg.max_grad_norm)
                check_finite("PPO gradient norm", grad_norm)
                self.optimizer.step()
                step_metrics = {
                    "policy_loss": pg_loss.item(), "value_loss": v_loss.item(), "entropy": ent.item(),
                    "grad_norm": grad_norm.item(), **pg_metrics,
                }
                for k, v in step_metrics.items():
                    sums[k] = sums.get(k, 0.0) + v
                count += 1
                if cfg.target_kl > 0 and pg_metrics["approx_kl"] > cfg.target_kl:
                    stop = True
                    break
            if stop:
                break
        self.policy.obs_rms.update(batch.states.reshape(t_len * n_envs, -1))
        self.updates += 1
        self.policy.version += 1
        explained = 1.0 - np.var(targets - baseline) / (np.var(targets) + 1e-8)
        lag_metrics = {} if weight is None else {"behaviour_weight_mean": weight.mean().item()}
        return {
            **lag_metrics,
            **{k: v / max(count, 1) for k, v in sums.items()},
            "explained_variance": float(explained),
            "learning_rate": self.optimizer.param_groups[0]["lr"],
            "reward_mean": float(np.mean(rewards)),
            "log_std_mean": self.policy.net.actor_log_std.mean().item(),
        }

    def state_dict(self) -> dict:
        return {
            "network": self.policy.net.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "obs_rms": self.policy.obs_rms.state_dict(),
            "return_scaler": self.return_scaler.state_dict(),
            "updates": self.updates,
            "version": self.policy.version,
        }

    def load_state_dict(self, state: dict) -> None:
        self.policy.net.load_state_dict(state["network"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.policy.obs_rms.load_state_dict(state["obs_rms"])
        self.return_scaler.load_state_dict(state["return_scaler"])
        self.updates = int(state["updates"])
        self.policy.version = int(state["version"])
