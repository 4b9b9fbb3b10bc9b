"""The trainer's submit script without a cluster: settings from the environment, the exact argv it
runs, what its job's runtime env carries, what it uploads, and its exit when the head never answers."""

from __future__ import annotations

import json
import os
import re
import socket
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from services.submit import (UPLOAD_EXCLUDES, SubmitSettings, runtime_env, settings_from, submit_argv,
                             train_argv)

REPO = Path(__file__).resolve().parents[2]

FULL_ENV = {
    "RAY_ADDRESS": "http://ray-head:8265", "VGAIFOSO_ALGO": "gaifo", "VGAIFOSO_ENV": "Hopper-v5",
    "VGAIFOSO_CONFIG": "configs/swimmer.toml", "VGAIFOSO_TOTAL_STEPS": "20000", "VGAIFOSO_SEED": "7",
    "VGAIFOSO_WORKERS": "4", "VGAIFOSO_ENVS_PER_WORKER": "3", "VGAIFOSO_REPLAY": "redis://redis:6379/0",
    "VGAIFOSO_METRICS_HOST": "0.0.0.0", "VGAIFOSO_METRICS_PORT": "9400", "VGAIFOSO_OUT": "/runs/hopper",
    "VGAIFOSO_EXTRA_ARGS": "--num-demos 5 --demos '/data/my demos.npz'", "VGAIFOSO_SUBMISSION_ID": "hopper-1",
}


def test_defaults_from_an_empty_environment():
    s = SubmitSettings.from_env({})
    assert s == SubmitSettings()
    assert (s.address, s.config, s.workers, s.envs_per_worker) == ("http://127.0.0.1:8265", "configs/main.toml", 2, 2)
    # nothing the config decides is overridden by default
    assert train_argv(s) == ["vgaifoso", "train", "--config", "configs/main.toml", "--workers", "2",
                             "--envs-per-worker", "2", "--metrics-host", "127.0.0.1", "--metrics-port", "0"]


def test_every_variable_reaches_the_train_command_in_order():
    s = SubmitSettings.from_env(FULL_ENV)
    assert train_argv(s) == [
        "vgaifoso", "train", "--config", "configs/swimmer.toml", "--algo", "gaifo", "--env", "Hopper-v5",
        "--total-steps", "20000", "--seed", "7", "--replay", "redis://redis:6379/0", "--out", "/runs/hopper",
        "--workers", "4", "--envs-per-worker", "3", "--metrics-host", "0.0.0.0", "--metrics-port", "9400",
        "--num-demos", "5", "--demos", "/data/my demos.npz"]


def test_the_job_finds_its_cluster_through_ray_address_not_a_flag():
    """The driver started by the job server has RAY_ADDRESS; an --address here would point at the
    job API (http://...:8265), which is not an address ray.init can join."""
    assert "--address" not in train_argv(SubmitSettings.from_env(FULL_ENV))


def test_empty_variables_count_as_unset():
    s = SubmitSettings.from_env({"VGAIFOSO_TOTAL_STEPS": "", "VGAIFOSO_ALGO": "", "VGAIFOSO_CONFIG": "",
                                 "VGAIFOSO_WORKERS": "", "RAY_ADDRESS": ""})
    assert (s.total_steps, s.algo, s.config, s.workers, s.address) == (None, None, None, 2, "http://127.0.0.1:8265")
    assert "--config" not in train_argv(s) and "--total-steps" not in train_argv(s)


@pytest.mark.parametrize("env, message", [
    ({"VGAIFOSO_WORKERS": "two"}, "VGAIFOSO_WORKERS='two' is not an integer"),
    ({"VGAIFOSO_WORKERS": "0"}, "VGAIFOSO_WORKERS=0 is out of range: use 1 to 4096"),
    ({"VGAIFOSO_METRICS_PORT": "70000"}, "VGAIFOSO_METRICS_PORT=70000 is out of range"),
    ({"VGAIFOSO_SEED": "-1"}, "VGAIFOSO_SEED=-1 is out of range"),
    ({"VGAIFOSO_HEAD_TIMEOUT_S": "nan"}, "VGAIFOSO_HEAD_TIMEOUT_S=nan is out of range"),
    ({"VGAIFOSO_REPLAY": "redis://redis:99999/0"}, "VGAIFOSO_REPLAY redis://redis:99999/0: Port out of range"),
    ({"VGAIFOSO_REPLAY": "redis://:hunter2@redis:6379/0"}, "VGAIFOSO_REPLAY=redis://:***@redis:6379/0 carries a password"),
    ({"VGAIFOSO_EXTRA_ARGS": "--replay redis://:hunter2@redis:6379/0"}, "VGAIFOSO_EXTRA_ARGS holds redis://:***@"),
    ({"RAY_ADDRESS": "ray-head:6379"}, "http(s):// address"),
])
def test_bad_values_are_refused_with_the_variable_named(env, message):
    with pytest.raises(ValueError, match=re.escape(message)) as err:
        SubmitSettings.from_env(env)
    assert "hunter2" not in str(err.value)


def test_flags_override_the_environment_and_extra_args_append():
    s, _ = settings_from(["--workers", "1", "--algo", "vgaifo-so", "--head-timeout-s", "2.5", "--", "--device", "cpu"],
                         FULL_ENV)
    assert (s.workers, s.algo, s.head_timeout_s, s.seed) == (1, "vgaifo-so", 2.5, 7)
    assert s.extra_args == ("--num-demos", "5", "--demos", "/data/my demos.npz", "--device", "cpu")


def test_submit_argv_is_ray_job_submit_with_the_train_command_after_the_separator():
    s = SubmitSettings.from_env(FULL_ENV)
    argv = submit_argv(s, ray="/venv/bin/ray")
    sep = argv.index("--")
    assert argv[:3] == ["/venv/bin/ray", "job", "submit"]
    assert argv[sep + 1:] == train_argv(s)
    head = dict(zip(argv[3:sep:2], argv[4:sep:2]))
    assert head["--address"] == "http://ray-head:8265" and head["--submission-id"] == "hopper-1"
    assert head["--working-dir"] == "."
    assert json.loads(head["--runtime-env-json"]) == runtime_env(s)
    assert "--no-wait" not in argv  # ray job submit follows the logs until the job ends


def test_submit_argv_needs_a_submission_id():
    with pytest.raises(ValueError, match="submission id"):
        submit_argv(SubmitSettings())


def test_runtime_env_carries_headless_rendering_and_the_forwarded_variables():
    env = runtime_env(SubmitSettings.from_env({"VGAIFOSO_CACHE": "/cache", "UNRELATED": "x"}))
    assert env["env_vars"] == {"MUJOCO_GL": "egl", "PYOPENGL_PLATFORM": "egl", "VGAIFOSO_CACHE": "/cache"}
    # a submitter's own choice of GL backend wins over the default
    osmesa = runtime_env(SubmitSettings.from_env({"MUJOCO_GL": "osmesa", "PYOPENGL_PLATFORM": "osmesa"}))
    assert osmesa["env_vars"]["MUJOCO_GL"] == "osmesa" and osmesa["env_vars"]["PYOPENGL_PLATFORM"] == "osmesa"
    assert {"/.venv", "/runs", "/.git", "/.env", "__pycache__"} <= set(env["excludes"])


def test_upload_leaves_out_venv_runs_and_secrets_even_without_a_gitignore(tmp_path):
    """The package Ray would build from the repository, ignoring .gitignore (an image's copy may have
    none): small, with the code, configs and shipped experts, and nothing of .venv, runs, .git, .env."""
    from ray._private.runtime_env.packaging import create_package

    package = tmp_path / "pkg.zip"
    create_package(str(REPO), package, include_gitignore=False, excludes=list(UPLOAD_EXCLUDES))
    names = zipfile.ZipFile(package).namelist()
    tops = {n.split("/")[0] for n in names}
    assert not tops & {".venv", "runs", ".git", ".env", ".pytest_cache"}, tops
    assert not [n for n in names if "__pycache__" in n or n.endswith(".pyc")]
    assert {"services/submit.py", "configs/main.toml", "tests/services/data/tiny_ray_job.toml"} <= set(names)
    assert any(n.startswith("experts/InvertedPendulum-v5/") for n in names)
    assert package.stat().st_size < 20 * 2**20  # Ray's limit is 512 MiB; ours is a few MB


def test_dry_run_prints_the_command_without_contacting_a_head():
    env = {**os.environ, **FULL_ENV}
    out = subprocess.run([sys.executable, "-m", "services.submit", "--dry-run"], cwd=REPO, env=env,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert " job submit --address http://ray-head:8265 --submission-id hopper-1 " in out.stdout
    assert out.stdout.rstrip().endswith("--num-demos 5 --demos '/data/my demos.npz'")


def test_unreachable_head_ends_with_a_clear_error_after_the_timeout():
    with socket.socket() as sock:  # a port nobody listens on
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    env = {**os.environ, "RAY_ADDRESS": f"http://127.0.0.1:{port}", "VGAIFOSO_HEAD_TIMEOUT_S": "2",
           "RAY_AUTH_TOKEN": "0" * 64}  # takes precedence over this user's ~/.ray/auth_token
    out = subprocess.run([sys.executable, "-m", "services.submit"], cwd=REPO, env=env, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 1
    assert f"waiting for the Ray job API at http://127.0.0.1:{port}" in out.stderr
    assert "did not answer within 2s" in out.stderr


def test_driver_forwards_only_what_the_job_does_not_set(monkeypatch):
    """Under `ray job submit` the job's runtime env may set MUJOCO_GL already; forwarding it again
    makes Ray refuse to merge the two, so the driver leaves such keys to the job."""
    import json

    from services.actors import runtime_env as driver_runtime_env

    monkeypatch.setenv("MUJOCO_GL", "egl")
    monkeypatch.setenv("VGAIFOSO_CACHE", "/c")
    monkeypatch.delenv("RAY_JOB_CONFIG_JSON_ENV_VAR", raising=False)
    assert driver_runtime_env()["env_vars"]["MUJOCO_GL"] == "egl"
    job = {"runtime_env": {"env_vars": {"MUJOCO_GL": "osmesa"}}, "metadata": {}}
    monkeypatch.setenv("RAY_JOB_CONFIG_JSON_ENV_VAR", json.dumps(job))
    forwarded = driver_runtime_env()["env_vars"]
    assert "MUJOCO_GL" not in forwarded and forwarded["VGAIFOSO_CACHE"] == "/c"
    assert forwarded["MALLOC_MMAP_THRESHOLD_"] == str(32 << 20)  # the actors' allocator setting, the job sets none
    job["runtime_env"]["env_vars"]["MALLOC_MMAP_THRESHOLD_"] = "131072"
    monkeypatch.setenv("RAY_JOB_CONFIG_JSON_ENV_VAR", json.dumps(job))
    assert "MALLOC_MMAP_THRESHOLD_" not in driver_runtime_env()["env_vars"]  # the job's own value stands


def test_a_ray_command_that_does_not_exist_is_refused_before_waiting_for_the_head(tmp_path):
    env = {**os.environ, "RAY_ADDRESS": "http://127.0.0.1:9", "VGAIFOSO_HEAD_TIMEOUT_S": "600"}
    out = subprocess.run([sys.executable, "-m", "services.submit", "--ray", str(tmp_path / "no-ray")], cwd=REPO,
                         env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert out.stderr.strip().splitlines()[-1] == f"submit: error: --ray {tmp_path / 'no-ray'} is not an executable; " \
        "give the path of Ray's `ray` command"
    assert "waiting for the Ray job API" not in out.stderr
