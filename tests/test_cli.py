"""The `vgaifoso` command line, run as a user would: real experts, real demos, real runs."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from vgaifoso_core.config import load_toml
from vgaifoso_core.demos import states_path_for
from vgaifoso_core.evaluation import HELD_OUT_FIRST_SEED
from vgaifoso_experiments.run_lock import hold_run_lock

REPO = Path(__file__).resolve().parent.parent


def vgaifoso(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run([sys.executable, "-m", "vgaifoso_cli.commands", *args], capture_output=True, text=True,
                          cwd=REPO, timeout=600)
    if check and proc.returncode != 0:
        raise AssertionError(f"exit {proc.returncode}\n{proc.stderr[-3000:]}")
    return proc


def test_expert_eval_json_reaches_the_shipped_return():
    out = json.loads(vgaifoso("expert", "eval", "--env", "InvertedPendulum-v5", "--episodes", "3", "--json").stdout)
    assert out["env"] == "InvertedPendulum-v5" and out["mean_return"] == 1000.0 and out["std_return"] == 0.0


def test_demos_record_writes_video_and_separate_states(tmp_path):
    out = tmp_path / "d.npz"
    rec = json.loads(vgaifoso("demos", "record", "--env", "InvertedPendulum-v5", "--episodes", "2", "--out", str(out),
                              "--frame-size", "48").stdout)
    assert rec["episodes"] == 2 and rec["mean_return"] == 1000.0 and rec["frames"] == 2 * 1001
    assert out.is_file() and states_path_for(out).is_file()
    # recording again to the same file refuses and leaves it as it was
    before = out.read_bytes()
    again = vgaifoso("demos", "record", "--env", "InvertedPendulum-v5", "--episodes", "1", "--out", str(out), check=False)
    assert again.returncode == 2 and "exists" in again.stderr and out.read_bytes() == before


@pytest.fixture(scope="module")
def small_run(tmp_path_factory, ip_demos):
    run = tmp_path_factory.mktemp("run") / "r"
    cfg = tmp_path_factory.mktemp("cfg") / "c.toml"
    cfg.write_text('eval_episodes = 1\nnum_demos = 3\n[env]\nnum_envs = 2\n[ppo]\nrollout_steps = 128\nminibatches = 4\n'
                   'epochs = 2\n[observer]\nminibatches_per_epoch = 2\nbatch_size = 32\n')
    proc = vgaifoso("train", "--algo", "vgaifo-so", "--env", "InvertedPendulum-v5", "--demos", str(ip_demos),
                    "--config", str(cfg), "--total-steps", "512", "--set", "ppo.init_log_std=-0.5",
                    "--set", "ppo.epochs=3", "--out", str(run))
    return run, json.loads(proc.stdout.strip().splitlines()[-1]), proc.stderr


def test_train_writes_plots_video_and_progress(small_run):
    run, summary, stderr = small_run
    assert summary["env_steps"] == 512 and summary["algo"] == "vgaifo-so"
    for name in ("learning_curve.png", "expert_vs_imitator.gif", "metrics.jsonl", "config.toml", "summary.json"):
        assert (run / name).stat().st_size > 0, name
    assert "it 2/2" in stderr and "eta" in stderr and "normalized return" in stderr
    # --set's keys on top of the file's, the file's other keys kept, the flags' own keys last
    cfg = load_toml(run / "config.toml")
    assert (cfg.ppo.init_log_std, cfg.ppo.epochs, cfg.ppo.minibatches, cfg.total_steps) == (-0.5, 3, 4, 512)


def test_eval_run_dir_json(small_run):
    run, summary, _ = small_run
    out = json.loads(vgaifoso("eval", str(run), "--episodes", "2", "--json").stdout)
    assert set(out) >= {"normalized_return", "mean_return", "env_steps", "algo", "env"}
    assert out["env_steps"] == 512 and out["algo"] == "vgaifo-so" and out["env"] == "InvertedPendulum-v5"
    assert out["mean_return"] > 0 and out["actions"] == "deterministic"
    sampled = [json.loads(vgaifoso("eval", str(run), "--episodes", "2", "--sampled", "--json", "--seed", seed).stdout)
               for seed in ("5", "5", "6")]
    assert all(s["actions"] == "sampled" and s["mean_return"] > 0 for s in sampled)
    assert sampled[0]["mean_return"] == sampled[1]["mean_return"]  # the seed fixes the noise too
    scaled = json.loads(vgaifoso("eval", str(run), "--episodes", "2", "--noise-scale", "1", "--json", "--seed", "5").stdout)
    assert scaled["mean_return"] == sampled[0]["mean_return"] and scaled["noise_scale"] == 1.0
    assert out["noise_scale"] == 0.0 and 0 < out["mean_length"] <= 1000
    for bad in (["--noise-scale", "-1"], ["--sampled", "--noise-scale", "0.5"]):
        proc = vgaifoso("eval", str(run), *bad, check=False)
        assert proc.returncode == 2 and "--noise-scale" in proc.stderr


def test_held_out_final_evaluation_is_recorded_and_redone_by_eval(small_run, tmp_path):
    """The trainer's final evaluation, on seeds no training or periodic evaluation used, is in the summary;
    `eval --held-out` (for runs made before it was recorded) plays the same episodes and records the same."""
    run, summary, stderr = small_run
    final = summary["final_eval"]
    assert final["episodes"] == 10 and final["first_seed"] == HELD_OUT_FIRST_SEED and "held-out final evaluation" in stderr
    assert final["normalized_return"] == pytest.approx(
        (final["mean_return"] - summary["random_return"]) / (summary["demonstrator_return"] - summary["random_return"]))
    copy = tmp_path / "copy"
    shutil.copytree(run, copy)
    written = json.loads((copy / "summary.json").read_text())
    (copy / "summary.json").write_text(json.dumps({k: v for k, v in written.items() if k != "final_eval"}))
    out = json.loads(vgaifoso("eval", str(copy), "--held-out", "--json").stdout)
    assert out["held_out"] and out["mean_return"] == final["mean_return"] and out["episodes"] == 10
    assert json.loads((copy / "summary.json").read_text()) == written  # recorded as the trainer did
    for bad, phrase in ((["--seed", "5"], "drop --seed"), (["--sampled"], "drop --seed")):
        proc = vgaifoso("eval", str(copy), "--held-out", *bad, check=False)
        assert proc.returncode == 2 and phrase in proc.stderr
    (copy / "summary.json").unlink()
    proc = vgaifoso("eval", str(copy), "--held-out", check=False)
    assert proc.returncode == 2 and "not complete" in proc.stderr and not (copy / "summary.json").exists()


def test_train_refuses_to_overwrite_a_run(small_run, ip_demos):
    run, _, _ = small_run
    before = (run / "checkpoint.pt").read_bytes()
    proc = vgaifoso("train", "--algo", "gaifo", "--env", "InvertedPendulum-v5", "--demos", str(ip_demos),
                    "--out", str(run), check=False)
    assert proc.returncode == 2 and "already holds a run" in proc.stderr
    assert (run / "checkpoint.pt").read_bytes() == before


def test_train_resume_of_a_run_another_process_trains_is_refused(small_run):
    """Two writers would interleave metrics rows and overwrite checkpoints: the second one stops at once."""
    run, _, _ = small_run
    files = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}
    with hold_run_lock(run):  # this test process stands in for the training that holds it
        proc = vgaifoso("train", "--resume", str(run), "--total-steps", "1024", check=False)
    assert proc.returncode == 2 and f"being trained by another process (pid {os.getpid()})" in proc.stderr
    assert {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()} == files


@pytest.mark.parametrize("args, phrase", [
    (["--env", "InvertedPendulum-v9"], "unknown env id"),
    (["--env", "Hopper-v5"], "recorded for InvertedPendulum-v5"),
    (["--config", "/nonexistent.toml"], "does not exist"),
    (["--num-demos", "50"], "num_demos"),
])
def test_train_bad_input_is_one_clear_line(args, phrase, ip_demos, tmp_path):
    proc = vgaifoso("train", "--algo", "vgaifo-so", "--env", "InvertedPendulum-v5", "--demos", str(ip_demos),
                    "--out", str(tmp_path / "x"), *args, check=False)
    assert proc.returncode == 2, proc.stderr[-2000:]
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("vgaifoso: error:") and phrase in lines[0], proc.stderr
    assert not (tmp_path / "x").exists()


def test_train_refuses_demos_of_another_frame_size(tmp_path, ip_demos):
    small = tmp_path / "small.npz"
    vgaifoso("demos", "record", "--env", "InvertedPendulum-v5", "--episodes", "1", "--out", str(small), "--frame-size", "32")
    proc = vgaifoso("train", "--algo", "vgaifo-so", "--env", "InvertedPendulum-v5", "--demos", str(small),
                    "--out", str(tmp_path / "y"), check=False)
    assert proc.returncode == 2 and "32x32" in proc.stderr and "64x64" in proc.stderr


def test_a_native_crash_after_the_command_started_prints_the_python_stack():
    """The CLI turns faulthandler on: a segfault in native code (here a read of address 0) leaves the Python
    stack on stderr, not a bare "Segmentation fault"."""
    crash = ("import ctypes, sys\n"
             "from vgaifoso_cli.commands import main\n"
             "try:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
             "def read_null():\n    ctypes.string_at(0)\n"
             "read_null()\n")
    done = subprocess.run([sys.executable, "-c", crash], capture_output=True, text=True, timeout=120)
    assert done.returncode != 0
    assert "Fatal Python error: Segmentation fault" in done.stderr and "read_null" in done.stderr, done.stderr[-2000:]
