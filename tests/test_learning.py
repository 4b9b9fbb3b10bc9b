"""Short real learning runs: imitation beats the untrained policy on InvertedPendulum-v5.

The deterministic initial policy already scores above uniform random play (it pushes no force), so
the bar here is the untrained policy's own normalized return plus a wide margin, not random's 0.
"""

from __future__ import annotations

import pytest

from vgaifoso_core.config import from_dict
from conftest import expert_states_for
from vgaifoso_core.demos import load_demo_video
from vgaifoso_core.trainer import ImitationTrainer


def run(algo, ip_demos, tmp_path, total_steps):
    cfg = from_dict({"algo": algo, "seed": 0, "total_steps": total_steps, "num_demos": 3, "eval_episodes": 3,
                     "stop_at_normalized_return": 0.95, "checkpoint_every": 100})
    video = load_demo_video(ip_demos, expect=cfg.env)
    trainer = ImitationTrainer(cfg, video, expert_states_for(algo, ip_demos, video), tmp_path, log=lambda _l: None)
    untrained = trainer.evaluate(3, seed=99)["normalized_return"]
    trainer.run()
    return untrained, trainer.best_normalized


@pytest.mark.slow
@pytest.mark.parametrize("algo, steps", [("gaifo", 40_960), ("vgaifo-so", 61_440)])
def test_imitation_learns_to_balance(algo, steps, ip_demos, tmp_path):
    untrained, best = run(algo, ip_demos, tmp_path, steps)
    assert untrained < 0.1
    assert best >= 0.5, f"{algo} reached only {best:.3f} in {steps} steps"
