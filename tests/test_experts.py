"""Every shipped expert still earns the return its expert.json claims (true reward, deterministic)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from vgaifoso_demonstrators.experts import evaluate_expert, load_expert
from vgaifoso_core.paths import experts_dir

SHIPPED = sorted(d.name for d in experts_dir().iterdir() if (d / "expert.json").is_file())
THRESHOLDS = {"InvertedPendulum-v5": 1000, "InvertedDoublePendulum-v5": 9000, "Hopper-v5": 2500,
              "Walker2d-v5": 3000, "HalfCheetah-v5": 2500, "Swimmer-v5": 100}


def test_the_pendulum_expert_ships():
    assert "InvertedPendulum-v5" in SHIPPED


@pytest.mark.slow
@pytest.mark.parametrize("env_id", SHIPPED)
def test_shipped_expert_matches_its_json(env_id):
    meta = json.loads((experts_dir() / env_id / "expert.json").read_text())
    assert meta["env"] == env_id and meta["eval_episodes"] == 10
    assert meta["mean_return"] >= THRESHOLDS.get(env_id, -np.inf), "the shipped expert is below its threshold"
    result = evaluate_expert(load_expert(env_id), episodes=3, seed=5000)
    # other seeds than the JSON's 10 episodes: allow 3 of its standard deviations and 5% of the mean
    slack = 3 * meta["std_return"] + 0.05 * abs(meta["mean_return"])
    assert result.mean_return >= meta["mean_return"] - slack, (result.returns, meta["mean_return"])
