"""Evaluation on the true env reward: deterministic policy, the standard env, and normalized return.

The env reward is read here and only here (and by expert training): imitators are scored with it,
never trained on it.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import gymnasium
import numpy as np

from .config import EnvConfig
from .envs import PairedEnv, play_episodes
from .paths import cache_dir, cache_entry_lock
from .returns import normalized_return

ActFn = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class EvalResult:
    returns: tuple[float, ...]
    lengths: tuple[int, ...]

    @property
    def mean_return(self) -> float:
        return float(np.mean(self.returns))

    @property
    def std_return(self) -> float:
        return float(np.std(self.returns))

    @property
    def mean_length(self) -> float:
        return float(np.mean(self.lengths))


def run_episodes(act: ActFn, env_cfg: EnvConfig, episodes: int, seed: int) -> EvalResult:
    """Episodes of the standard env (termination as the env defines it), seeds seed, seed+1, ..."""
    played = play_episodes(replace(env_cfg, fixed_horizon=False), act, episodes, seed)
    return EvalResult(tuple(e.total_return for e in played), tuple(e.length for e in played))


HELD_OUT_FIRST_SEED = 1_000_000_000
"""Episode seeds of a run's held-out final evaluation: HELD_OUT_FIRST_SEED, +1, ... Training envs take the
run's seed plus small offsets and the periodic evaluations 100_000 + iteration + episode, so no training
or periodic-evaluation episode starts where a held-out one does; every run meets the same held-out starts."""

FINAL_EVAL_KEY = "final_eval"  # summary.json: the held-out final evaluation (`held_out_summary`)


def reported_score(summary: dict) -> tuple[float | None, str]:
    """(normalized return, what it is) of a finished run's summary.json: its held-out final where it has
    one, else its last periodic evaluation (runs made before the held-out one existed), named as such so
    that no message passes the one off as the other."""
    final = summary.get(FINAL_EVAL_KEY)
    value, what = ((final.get("normalized_return"), "held-out final") if isinstance(final, dict)
                   else (summary.get("normalized_return"), "last evaluation"))
    if isinstance(value, (int, float)) and math.isfinite(value):
        return float(value), what
    return None, what


def figure_text(value: float | None, digits: int = 3) -> str:
    """A figure as every message and table prints it: `digits` decimals, "-" where there is none (None or
    NaN), so that a missing score never reads as a number."""
    return "-" if value is None or math.isnan(value) else f"{value:.{digits}f}"


def held_out_evaluation(act: ActFn, env_cfg: EnvConfig, episodes: int) -> EvalResult:
    """The run's reported score: `episodes` episodes on seeds no training or periodic evaluation used.
    Periodic evaluations steer stopping (and a run stopped at a target reports a maximum by construction);
    this one steers nothing, so it is the number a table may show."""
    return run_episodes(act, env_cfg, episodes, HELD_OUT_FIRST_SEED)


def held_out_summary(result: EvalResult, random_ret: float, demonstrator_return: float) -> dict[str, float | int]:
    """The `final_eval` block of summary.json."""
    return {"episodes": len(result.returns), "first_seed": HELD_OUT_FIRST_SEED, "mean_return": result.mean_return,
            "std_return": result.std_return, "mean_length": result.mean_length,
            "normalized_return": normalized_return(result.mean_return, random_ret, demonstrator_return)}


RANDOM_RETURNS_FILE = "random_returns.json"  # in the cache: {random_return_key: mean return}


def random_return_key(env_cfg: EnvConfig, episodes: int = 50, seed: int = 12345) -> str:
    return f"{env_cfg.id}|gymnasium-{gymnasium.__version__}|{episodes}|{seed}"


def random_return(env_cfg: EnvConfig, episodes: int = 50, seed: int = 12345) -> float:
    """Mean return of uniform random actions, measured once per env id and cached on disk."""
    key = random_return_key(env_cfg, episodes, seed)
    path = cache_dir() / RANDOM_RETURNS_FILE
    table = _read_table(path)
    if key not in table:
        with cache_entry_lock(path):
            # Re-read under the lock: another process may have measured it, or added another env's
            # entry, while this one waited; writing back the table read before would drop that entry.
            table = _read_table(path)
            if key not in table:
                table[key] = _measure_random_return(env_cfg, episodes, seed)
                tmp = path.with_suffix(".tmp")
                tmp.write_text(json.dumps(table, indent=1, sort_keys=True))
                tmp.replace(path)
    return float(table[key])


def _read_table(path: Path) -> dict[str, float]:
    return json.loads(path.read_text()) if path.is_file() else {}


def _measure_random_return(env_cfg: EnvConfig, episodes: int, seed: int) -> float:
    env = PairedEnv(env_cfg, seed=seed, render=False, for_evaluation=True)
    low, high = env.action_low, env.action_high
    env.close()
    rng = np.random.default_rng(seed)
    return run_episodes(lambda _s: rng.uniform(low, high), env_cfg, episodes, seed).mean_return


def normalize(mean_return: float, env_cfg: EnvConfig, demonstrator_return: float) -> float:
    return normalized_return(mean_return, random_return(env_cfg), demonstrator_return)
