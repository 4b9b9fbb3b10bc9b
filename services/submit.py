"""Submit one training run to a Ray cluster with `ray job submit`, follow it, exit with its outcome.

This is what the docker-compose `trainer` container runs (`python -m services.submit`): it waits for
the head's job API, submits `vgaifoso train` with the repository as the job's working dir, streams
the job's logs, and exits 0 only if the job SUCCEEDED (`ray job submit` itself exits 0 on STOPPED).
The job's driver runs on the cluster, which sets RAY_ADDRESS for it, so `vgaifoso train` joins that
cluster instead of starting a Ray of its own.

Settings come from environment variables (flags override them):

    RAY_ADDRESS               job server of the head           default http://127.0.0.1:8265
    VGAIFOSO_CONFIG           TOML config, relative to the working dir  default configs/main.toml
    VGAIFOSO_ALGO             --algo                           default: the config's
    VGAIFOSO_ENV              --env                            default: the config's
    VGAIFOSO_TOTAL_STEPS      --total-steps                    default: the config's
    VGAIFOSO_SEED             --seed                           default: the config's
    VGAIFOSO_WORKERS          --workers                        default 2
    VGAIFOSO_ENVS_PER_WORKER  --envs-per-worker                default 2
    VGAIFOSO_REPLAY           --replay redis://host:port/db    default: the embedded store
                              (no password in it: see below)
    VGAIFOSO_METRICS_HOST     exporter bind address            default 127.0.0.1 (to be scraped: the
                              head's address on the private network Prometheus scrapes from)
    VGAIFOSO_METRICS_PORT     exporter port (0: a free one)    default 0
    VGAIFOSO_OUT              run folder on the head           default: runs/... inside the job's
                              (unpacked, temporary) working dir, so give an absolute path to keep it
    VGAIFOSO_EXTRA_ARGS       more `vgaifoso train` flags, shell-quoted   default none
    VGAIFOSO_WORKING_DIR      folder uploaded as the job's working dir    default .
    VGAIFOSO_SUBMISSION_ID    job id                           default vgaifoso-<algo>-<random>
    VGAIFOSO_HEAD_TIMEOUT_S   how long to wait for the job API default 300

MUJOCO_GL and PYOPENGL_PLATFORM (egl unless set here) and the other variables of
`services.actors.FORWARDED_ENV` that are set here reach the job through `--runtime-env-json`.

No secret is sent with the job. Its entrypoint is the driver's argv, logged here, stored by the job
API and shown by `ray job list`; its runtime env is also in this process's argv. So a Redis URL that
carries a password is refused, and the job's driver takes the password from $VGAIFOSO_REDIS_PASSWORD
in the environment of the head node it runs on (docs/deployment.md).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import secrets
import shlex
import shutil
import subprocess
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, fields, replace

from vgaifoso_core.config import RANGES
from vgaifoso_core.inputs import PASSWORD_ENV, redacted, redis_url

from .actors import FORWARDED_ENV
from .commands import train_command

UPLOAD_EXCLUDES = ("/.git", "/.venv", "/venv", "/runs", "/.env", "/build", "/dist", "/.cache", "/.pytest_cache", "/tmp",
                   "__pycache__", "*.pyc", "*.egg-info", "MUJOCO_LOG.TXT")
"""Never part of the job's working dir (gitwildmatch; a leading / anchors at its root): virtual envs,
run folders and caches are large, `.env` holds the deployment's secrets. Ray also honours the dir's
.gitignore, but a container image's copy of the repository may have none."""

RENDER_ENV_DEFAULTS = {"MUJOCO_GL": "egl", "PYOPENGL_PLATFORM": "egl"}
"""Headless rendering in the job's processes, unless the submitter sets otherwise (docs/background.md)."""

TERMINAL_STATES = ("SUCCEEDED", "FAILED", "STOPPED")


class SubmitError(RuntimeError):
    """The head never answered, or the job could not be followed; the message says which."""


def _opt_int(value: str | None, name: str) -> int | None:
    if value is None or value.strip() == "":
        return None
    try:
        return int(value)
    except ValueError:
        raise ValueError(f"{name}={value!r} is not an integer") from None


def _int_or(value: str | None, name: str, default: int) -> int:
    parsed = _opt_int(value, name)
    return default if parsed is None else parsed


def _float_or(value: str | None, name: str, default: float) -> float:
    if value is None or value.strip() == "":
        return default
    try:
        return float(value)
    except ValueError:
        raise ValueError(f"{name}={value!r} is not a number") from None


def _opt_str(value: str | None) -> str | None:
    return value if value not in (None, "") else None


@dataclass(frozen=True)
class SubmitSettings:
    """One submission: where it goes and which experiment it trains (None: the config's value)."""

    # Job server of the head (the dashboard's HTTP address).
    address: str = "http://127.0.0.1:8265"
    # TOML config, a path inside the working dir.
    config: str | None = "configs/main.toml"
    # Algorithm; None keeps the config's.
    algo: str | None = None
    # Gymnasium env id; None keeps the config's.
    env: str | None = None
    # Env steps to train for; None keeps the config's.
    total_steps: int | None = None
    # Seed; None keeps the config's.
    seed: int | None = None
    # Rollout worker actors.
    workers: int = 2
    # Envs stepped by each worker.
    envs_per_worker: int = 2
    # Replay store redis:// URL; None: the embedded store.
    replay: str | None = None
    # Prometheus exporter bind address, in the job's driver (on the head).
    metrics_host: str = "127.0.0.1"
    # Exporter port; 0 picks a free one (printed in the job's log).
    metrics_port: int = 0
    # Run folder, as seen by the job's driver; None: runs/... in the job's temporary working dir.
    out: str | None = None
    # More `vgaifoso train` arguments, appended as given.
    extra_args: tuple[str, ...] = ()
    # Folder uploaded as the job's working dir.
    working_dir: str = "."
    # Job id; None: one is made up when submitting.
    submission_id: str | None = None
    # Seconds to wait for the job API to answer before giving up.
    head_timeout_s: float = 300.0
    # Environment variables for every process of the job.
    env_vars: Mapping[str, str] = field(default_factory=lambda: dict(RENDER_ENV_DEFAULTS))

    def __post_init__(self) -> None:
        steps, seed = RANGES["total_steps"], RANGES["seed"]  # the config keys these set
        ranges = (("VGAIFOSO_WORKERS", self.workers, 1, 4096), ("VGAIFOSO_ENVS_PER_WORKER", self.envs_per_worker, 1, 4096),
                  ("VGAIFOSO_METRICS_PORT", self.metrics_port, 0, 65535),
                  ("VGAIFOSO_TOTAL_STEPS", self.total_steps, int(steps.lo), int(steps.hi)),
                  ("VGAIFOSO_SEED", self.seed, int(seed.lo), int(seed.hi)),
                  ("VGAIFOSO_HEAD_TIMEOUT_S", self.head_timeout_s, 0.001, 1e7))
        for name, value, lo, hi in ranges:
            if value is not None and not (math.isfinite(value) and lo <= value <= hi):
                raise ValueError(f"{name}={value!r} is out of range: use {lo} to {hi}")
        if self.replay is not None:
            parts = redis_url("VGAIFOSO_REPLAY", self.replay)
            if parts.password is not None:
                raise ValueError(f"VGAIFOSO_REPLAY={redacted(self.replay)} carries a password, which would travel in the "
                                 f"job's entrypoint (argv, logs, the job API); give redis://host:port/db and set "
                                 f"{PASSWORD_ENV} on the head node, where the job's driver runs")
        for arg in self.extra_args:
            if arg.startswith(("redis://", "rediss://")) and redis_url("VGAIFOSO_EXTRA_ARGS", arg).password is not None:
                raise ValueError(f"VGAIFOSO_EXTRA_ARGS holds {redacted(arg)}: a password in the job's entrypoint; "
                                 f"set {PASSWORD_ENV} on the head node instead")
        if not self.address.startswith(("http://", "https://")):
            raise ValueError(f"RAY_ADDRESS={self.address!r}: the job API is an http(s):// address, e.g. "
                             "http://ray-head:8265 (not the GCS host:6379)")

    @staticmethod
    def from_env(environ: Mapping[str, str]) -> SubmitSettings:
        """Settings from VGAIFOSO_* variables (see the module docstring); unset or empty ones keep defaults."""
        d = SubmitSettings()
        get = environ.get
        env_vars = dict(RENDER_ENV_DEFAULTS)
        env_vars.update({k: environ[k] for k in FORWARDED_ENV if _opt_str(environ.get(k))})
        return SubmitSettings(
            address=_opt_str(get("RAY_ADDRESS")) or d.address,
            config=_opt_str(get("VGAIFOSO_CONFIG", d.config)),
            algo=_opt_str(get("VGAIFOSO_ALGO")),
            env=_opt_str(get("VGAIFOSO_ENV")),
            total_steps=_opt_int(get("VGAIFOSO_TOTAL_STEPS"), "VGAIFOSO_TOTAL_STEPS"),
            seed=_opt_int(get("VGAIFOSO_SEED"), "VGAIFOSO_SEED"),
            workers=_int_or(get("VGAIFOSO_WORKERS"), "VGAIFOSO_WORKERS", d.workers),
            envs_per_worker=_int_or(get("VGAIFOSO_ENVS_PER_WORKER"), "VGAIFOSO_ENVS_PER_WORKER", d.envs_per_worker),
            replay=_opt_str(get("VGAIFOSO_REPLAY")),
            metrics_host=_opt_str(get("VGAIFOSO_METRICS_HOST")) or d.metrics_host,
            metrics_port=_int_or(get("VGAIFOSO_METRICS_PORT"), "VGAIFOSO_METRICS_PORT", d.metrics_port),
            out=_opt_str(get("VGAIFOSO_OUT")),
            extra_args=tuple(shlex.split(get("VGAIFOSO_EXTRA_ARGS", ""))),
            working_dir=_opt_str(get("VGAIFOSO_WORKING_DIR")) or d.working_dir,
            submission_id=_opt_str(get("VGAIFOSO_SUBMISSION_ID")),
            head_timeout_s=_float_or(get("VGAIFOSO_HEAD_TIMEOUT_S"), "VGAIFOSO_HEAD_TIMEOUT_S", d.head_timeout_s),
            env_vars=env_vars,
        )


def train_argv(s: SubmitSettings) -> list[str]:
    """The job's entrypoint: `vgaifoso train` with only the flags that are set (no --address: the
    driver finds the cluster through the RAY_ADDRESS the job server gives it)."""
    return train_command(["vgaifoso"], [
        ("--config", s.config), ("--algo", s.algo), ("--env", s.env), ("--total-steps", s.total_steps),
        ("--seed", s.seed), ("--replay", s.replay), ("--out", s.out), ("--workers", s.workers),
        ("--envs-per-worker", s.envs_per_worker), ("--metrics-host", s.metrics_host), ("--metrics-port", s.metrics_port),
    ], extra=s.extra_args)


def runtime_env(s: SubmitSettings) -> dict:
    """The job's runtime env: environment variables, and what to leave out of the uploaded working dir."""
    return {"env_vars": dict(s.env_vars), "excludes": list(UPLOAD_EXCLUDES)}


def submit_argv(s: SubmitSettings, ray: str = "ray") -> list[str]:
    """`ray job submit ... -- vgaifoso train ...`; it follows the job's logs until the job ends."""
    if s.submission_id is None:
        raise ValueError("submit_argv needs a submission id (SubmitSettings.submission_id)")
    return [ray, "job", "submit", "--address", s.address, "--submission-id", s.submission_id,
            "--working-dir", s.working_dir, "--runtime-env-json", json.dumps(runtime_env(s), sort_keys=True),
            "--", *train_argv(s)]


def job_api_client(address: str):
    """A `JobSubmissionClient` once the head's job API answers its version check, else None. A
    refused token is not "not ready yet": it raises SubmitError at once, naming the fix."""
    import requests
    from ray.exceptions import AuthenticationError
    from ray.job_submission import JobSubmissionClient

    try:
        # the client sends the cluster token (RAY_AUTH_TOKEN, RAY_AUTH_TOKEN_PATH or ~/.ray/auth_token)
        return JobSubmissionClient(address)
    except (ConnectionError, requests.ConnectionError, requests.Timeout):
        return None
    except requests.HTTPError as exc:
        code = exc.response.status_code if exc.response is not None else None
        if code in (401, 403):
            raise SubmitError(f"the job API at {address} refused this client's token (HTTP {code}): give it the "
                              "head's token (`ray get-auth-token` on the head) in RAY_AUTH_TOKEN, or run both "
                              "sides with RAY_AUTH_MODE=disabled") from exc
        return None  # e.g. 502/503 from a proxy while the head starts
    except AuthenticationError as exc:
        raise SubmitError(f"no Ray auth token for {address}: {exc}") from exc


def wait_for_job_api(address: str, timeout_s: float, log: Callable[[str], None], poll_s: float = 1.0,
                     report_every_s: float = 10.0):
    """Poll the job API until it answers (returns its client) or `timeout_s` passes (SubmitError)."""
    start = time.monotonic()
    last_report = -report_every_s
    while True:
        client = job_api_client(address)
        waited = time.monotonic() - start
        if client is not None:
            log(f"job API at {address} answers after {waited:.0f}s")
            return client
        if waited >= timeout_s:
            raise SubmitError(f"the Ray job API at {address} did not answer within {timeout_s:.0f}s: is the head "
                              f"running, with its dashboard bound to an address reachable from here "
                              f"(ray start --head --dashboard-host with the head's private address, or an SSH tunnel to its "
                              f"loopback: the job API runs any command it is sent)? RAY_ADDRESS must be http://HOST:PORT "
                              f"of the dashboard (8265 by default)")
        if waited - last_report >= report_every_s:
            log(f"waiting for the Ray job API at {address} ({waited:.0f}s of {timeout_s:.0f}s)")
            last_report = waited
        time.sleep(poll_s)


def final_status(client, submission_id: str, unreachable_timeout_s: float, log: Callable[[str], None],
                 poll_s: float = 5.0, report_every_s: float = 60.0) -> str:
    """The job's terminal status, polled: the log stream can end before the job does (a dropped
    connection), so a still-running job is waited for; gives up only if the API stops answering."""
    last_answer = time.monotonic()
    last_report = 0.0
    while True:
        try:
            status = str(client.get_job_status(submission_id).value)
            last_answer = time.monotonic()
        except (ConnectionError, OSError) as exc:  # requests' errors are OSErrors
            if time.monotonic() - last_answer > unreachable_timeout_s:
                raise SubmitError(f"lost the job API for {unreachable_timeout_s:.0f}s while job {submission_id} "
                                  f"ran ({exc}); the job may still be running on the cluster") from exc
            status = "UNREACHABLE"
        if status in TERMINAL_STATES:
            return status
        if time.monotonic() - last_report >= report_every_s:
            log(f"job {submission_id} is {status}; waiting for it to end")
            last_report = time.monotonic()
        time.sleep(poll_s)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m services.submit", description=__doc__.splitlines()[0],
                                epilog="Flags override the environment variables listed in the module docstring.")
    for f in fields(SubmitSettings):
        if f.name in ("env_vars", "extra_args"):
            continue
        p.add_argument(f"--{f.name.replace('_', '-')}", dest=f.name, default=None)
    p.add_argument("--ray", default=None, help="the `ray` executable (default: the one beside this Python)")
    p.add_argument("--dry-run", action="store_true", help="print the command and exit")
    p.add_argument("extra_args", nargs="*", help="after --: more `vgaifoso train` arguments")
    return p


_NUMERIC_FLAGS: dict[str, Callable[[str], object]] = {
    "total_steps": int, "seed": int, "workers": int, "envs_per_worker": int, "metrics_port": int,
    "head_timeout_s": float}


def settings_from(argv: Sequence[str] | None, environ: Mapping[str, str]) -> tuple[SubmitSettings, argparse.Namespace]:
    """Environment first, then any flags given."""
    args = build_parser().parse_args(argv)
    s = SubmitSettings.from_env(environ)
    names = {f.name for f in fields(SubmitSettings)} - {"env_vars", "extra_args"}
    changes: dict = {}
    for name in names:
        value = getattr(args, name)
        if value is None:
            continue
        try:
            changes[name] = _NUMERIC_FLAGS.get(name, str)(value)
        except ValueError:
            raise ValueError(f"--{name.replace('_', '-')} {value!r} is not a number") from None
    if args.extra_args:
        changes["extra_args"] = s.extra_args + tuple(args.extra_args)
    return replace(s, **changes), args


def _ray_executable() -> str:
    beside = os.path.join(os.path.dirname(sys.executable), "ray")
    return beside if os.access(beside, os.X_OK) else (shutil.which("ray") or "ray")


def _log(line: str) -> None:
    print(f"[submit] {line}", file=sys.stderr, flush=True)


def main(argv: Sequence[str] | None = None, environ: Mapping[str, str] | None = None) -> int:
    try:
        s, args = settings_from(argv, os.environ if environ is None else environ)
    except ValueError as exc:
        print(f"submit: error: {exc}", file=sys.stderr)
        return 2
    if s.submission_id is None:
        s = replace(s, submission_id=f"vgaifoso-{s.algo or 'run'}-{secrets.token_hex(4)}")
    if (os.environ if environ is None else environ).get(PASSWORD_ENV):
        _log(f"note: {PASSWORD_ENV} is set here but is not sent with the job (it would show in its runtime env "
             "and entrypoint); the job's driver reads it on the head node")
    command = submit_argv(s, args.ray or _ray_executable())
    if args.dry_run:
        print(shlex.join(command))
        return 0
    if shutil.which(command[0]) is None:  # before waiting minutes for the head
        print(f"submit: error: --ray {command[0]} is not an executable; give the path of Ray's `ray` command",
              file=sys.stderr)
        return 2
    try:
        client = wait_for_job_api(s.address, s.head_timeout_s, _log)
        _log(f"submitting {s.submission_id}: {shlex.join(train_argv(s))}")
        submitted = subprocess.run(command, check=False)
        try:
            status = final_status(client, s.submission_id, s.head_timeout_s, _log)
        except RuntimeError as exc:  # the client's "job does not exist": the submission itself failed
            if submitted.returncode != 0 and not isinstance(exc, SubmitError):
                raise SubmitError(f"ray job submit failed (exit {submitted.returncode}) before job "
                                  f"{s.submission_id} existed") from exc
            raise
    except SubmitError as exc:
        _log(f"error: {exc}")
        return 1
    _log(f"job {s.submission_id} {status} (ray job submit exited {submitted.returncode})")
    return 0 if status == "SUCCEEDED" else 1

if __name__ == "__main__":
    raise SystemExit(main())
