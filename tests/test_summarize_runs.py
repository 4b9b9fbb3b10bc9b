"""scripts/summarize_runs.py: the per-run figures that report notes quote, against hand-computed ones."""

from __future__ import annotations

import importlib.util
from pathlib import Path

from conftest import tiny_config
from vgaifoso_reporting.report import RunRecord

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "summarize_runs.py"


def _script():
    spec = importlib.util.spec_from_file_location("summarize_runs", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _rows():
    # Six evaluations (0.1 ... 0.6 but the best, 0.9, at 20k) and D/observer rows on every iteration.
    scores = [0.1, 0.9, 0.3, 0.4, 0.5, 0.6]
    rows = []
    for i, score in enumerate(scores, start=1):
        rows.append({"iteration": i, "env_steps": 10_000 * i, "wall_time_s": 60.0 * i,
                     "discriminator_accuracy": 0.5 + 0.1 * (i % 2), "observer_l2_error_expert": float(i),
                     "normalized_return": score, "eval_mean_return": 100 * score})
    return rows


def test_a_finished_run_row_quotes_its_held_out_final_last_five_best_and_late_means():
    summary = {"num_demos": 10, "wall_time_s": 390.0,
               "final_eval": {"normalized_return": 0.55, "mean_return": 55.0}}
    run = RunRecord(Path("r"), tiny_config("vgaifo-so"), tuple(_rows()), summary)
    cells = _script().run_row(run, target=0.8, last=2, variant="ppo.init_log_std=-0.5")
    # last 5: (0.9 + 0.3 + 0.4 + 0.5 + 0.6) / 5 = 0.54; observer over the last 2 iterations (5, 6) = 5.5;
    # D over them (0.6, 0.5) = 0.55; the target 0.8 first reached at 20k steps.
    assert cells[4:] == ["`ppo.init_log_std=-0.5`", "0.550", "55", "0.540", "0.900 (20k)", "20,000", "5.50", "0.55", "60,000", "6.5 min"]


def test_a_running_run_says_its_final_is_a_periodic_one_and_that_it_runs():
    run = RunRecord(Path("r"), tiny_config("gaifo"), tuple(_rows()[:3]), None)
    cells = _script().run_row(run, target=0.95, last=20)
    assert cells[4] == "default" and cells[5] == "0.300 (last periodic)" and cells[9] == "not reached"
    assert cells[-1] == "3.0 min (running)"
