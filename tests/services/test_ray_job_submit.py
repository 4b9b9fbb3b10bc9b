"""`ray job submit ... -- vgaifoso train` against a real, private Ray head, and the trainer
container's submit script (`python -m services.submit`) against the same head.

The head is started by this module (tests/services/ray_head.py) on loopback with free ports and
stopped by its process group, never `ray stop`. Runs are tiny (2 iterations of 2 workers x 1 env x
128 steps) and use the session's three recorded demos, so nothing is recorded in the job.
"""

from __future__ import annotations

import json
import subprocess
import sys
import uuid
from pathlib import Path

import pytest
from ray_head import RayHead, ray_head  # noqa: F401  (pytest fixture)

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[2]
TINY = "tests/services/data/tiny_ray_job.toml"  # a path inside the uploaded working dir
JOB_TIMEOUT_S = 300


def summary_line(output: str) -> dict:
    """The JSON summary `vgaifoso train` prints last on its stdout (inside the job's log)."""
    lines = [line for line in output.splitlines() if line.startswith('{"algo"')]
    assert lines, f"no summary line in the job's output:\n{output[-4000:]}"
    return json.loads(lines[-1])


def assert_joined_the_head(head: RayHead, submission_id: str) -> None:
    """The job's driver registered with this head's GCS (it has a Ray job id and driver info), and its
    actors ran in this cluster under that id: `vgaifoso train` joined, it did not start a Ray of its own."""
    info = head.job_info(submission_id)
    assert info["job_id"] and info["driver_info"], info
    classes = sorted(a["class_name"] for a in head.actors_of(info["job_id"]))
    assert classes.count("RolloutWorkerActor") == 2, classes
    assert {"PolicyLearnerActor", "RewardLearnerActor"} <= set(classes), classes


def test_ray_job_submit_runs_vgaifoso_train_on_the_existing_cluster(ray_head, ip_demos, tmp_path):
    submission_id = f"plain-{uuid.uuid4().hex[:8]}"
    out_dir = tmp_path / "run"
    command = [str(Path(sys.executable).parent / "ray"), "job", "submit", "--address", ray_head.job_address,
               "--submission-id", submission_id, "--working-dir", str(REPO), "--",
               "vgaifoso", "train", "--algo", "gaifo", "--env", "InvertedPendulum-v5", "--config", TINY,
               "--total-steps", "512", "--demos", str(ip_demos), "--workers", "2", "--envs-per-worker", "1",
               "--out", str(out_dir)]
    done = subprocess.run(command, env=ray_head.client_env(), capture_output=True, text=True, timeout=JOB_TIMEOUT_S)
    output = done.stdout + done.stderr
    assert done.returncode == 0, output[-4000:]
    assert ray_head.job_info(submission_id)["status"] == "SUCCEEDED"
    # the training log, streamed back by ray job submit
    assert "gaifo on InvertedPendulum-v5: 2 iterations of 256 steps, 3 demos" in output
    assert "it 1/2 | steps 256" in output and "it 2/2 | steps 512" in output
    summary = summary_line(output)
    assert (summary["algo"], summary["env_steps"], summary["iterations"]) == ("gaifo", 512, 2)
    assert summary["run_dir"] == str(out_dir) and summary["num_demos"] == 3
    # the run folder was written where the job was told, with one metrics line per iteration
    metrics = [json.loads(line) for line in (out_dir / "metrics.jsonl").read_text().splitlines()]
    assert [m["env_steps"] for m in metrics] == [256, 512]
    assert all(m["policy_version"] == i + 1 for i, m in enumerate(metrics))
    assert_joined_the_head(ray_head, submission_id)


def run_submit(head: RayHead, tmp_path: Path, ip_demos: Path, **env: str) -> tuple[subprocess.CompletedProcess, str]:
    submission_id = f"submit-{uuid.uuid4().hex[:8]}"
    settings = {"RAY_ADDRESS": head.job_address, "VGAIFOSO_CONFIG": TINY, "VGAIFOSO_WORKERS": "2",
                "VGAIFOSO_ENVS_PER_WORKER": "1", "VGAIFOSO_OUT": str(tmp_path / "run"),
                "VGAIFOSO_EXTRA_ARGS": f"--demos {ip_demos}", "VGAIFOSO_SUBMISSION_ID": submission_id,
                "VGAIFOSO_WORKING_DIR": str(REPO), "VGAIFOSO_HEAD_TIMEOUT_S": "60", **env}
    done = subprocess.run([sys.executable, "-m", "services.submit"], cwd=REPO, env=head.client_env(**settings),
                          capture_output=True, text=True, timeout=JOB_TIMEOUT_S)
    return done, submission_id


def test_submit_script_trains_vgaifo_so_with_rendering_env_forwarded(ray_head, ip_demos, tmp_path):
    """The trainer container's code path: settings from the environment, the head's job API awaited,
    the job followed to its end, exit 0 because it SUCCEEDED; frames were rendered and stored."""
    done, submission_id = run_submit(ray_head, tmp_path, ip_demos, VGAIFOSO_ALGO="vgaifo-so",
                                     VGAIFOSO_TOTAL_STEPS="512", VGAIFOSO_SEED="5")
    output = done.stdout + done.stderr
    assert done.returncode == 0, output[-4000:]
    assert f"[submit] job API at {ray_head.job_address} answers" in done.stderr
    assert f"[submit] job {submission_id} SUCCEEDED" in done.stderr
    info = ray_head.job_info(submission_id)
    assert info["status"] == "SUCCEEDED"
    assert info["runtime_env"]["env_vars"]["MUJOCO_GL"] == "egl"
    assert info["runtime_env"]["env_vars"]["PYOPENGL_PLATFORM"] == "egl"
    summary = summary_line(output)
    assert (summary["algo"], summary["seed"], summary["env_steps"]) == ("vgaifo-so", 5, 512)
    metrics = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert all(m["records_written"] >= 256 for m in metrics)  # 2 workers x 128 steps, plus reset frames
    assert "observer_l2_error_expert" in metrics[-1]
    assert_joined_the_head(ray_head, submission_id)


def test_submit_script_exits_nonzero_when_the_job_fails(ray_head, ip_demos, tmp_path):
    done, submission_id = run_submit(ray_head, tmp_path, ip_demos, VGAIFOSO_ALGO="gaifo",
                                     VGAIFOSO_ENV="NoSuchEnv-v0")
    assert done.returncode == 1, (done.stdout + done.stderr)[-4000:]
    assert ray_head.job_info(submission_id)["status"] == "FAILED"
    assert f"[submit] job {submission_id} FAILED" in done.stderr
