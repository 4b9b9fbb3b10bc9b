"""The `vgaifoso` command: the core's commands, with `train` on Ray by default.

`vgaifoso train` starts a local Ray (or joins `--address` / $RAY_ADDRESS), runs rollout workers and
learner actors, serves Prometheus metrics, and writes the same run folder as the serial trainer.
`--serial` runs everything in this process (tests, debugging), and serves the same metrics.

The Redis password never needs to be on the command line, where every user of the machine can read it
(`ps`, /proc/PID/cmdline, a Ray job's entrypoint): `--replay redis://host:port/db` takes it from
$VGAIFOSO_REDIS_PASSWORD or from the file `--replay-password-file` names. A password in the URL is
still accepted, with a warning.
"""

from __future__ import annotations

import argparse
import functools
import os
import sys
import uuid
from collections.abc import Mapping
from pathlib import Path
from urllib.parse import quote

from vgaifoso_cli import commands as core_cli
from vgaifoso_core import inputs
from vgaifoso_core.inputs import PASSWORD_ENV, UsageError


def replay_url(url: str, password_file: str | None, environ: Mapping[str, str]) -> str:
    """The `--replay` URL with its password put in (in memory only: what the store's clients connect
    with), from the URL itself, else --replay-password-file, else $VGAIFOSO_REDIS_PASSWORD; a URL without
    any stays as it is (a server without a password). Every part of the URL is checked first."""
    parts = inputs.redis_url("--replay", url)
    if parts.password is not None:
        if password_file:
            raise UsageError("--replay carries a password and --replay-password-file names another; give one of them")
        core_cli._log(f"warning: --replay holds a password, which any user of this machine can read in its "
                      f"process list; pass it in ${PASSWORD_ENV} or --replay-password-file instead")
        return url
    if password_file:
        path = Path(password_file)
        try:
            password = path.read_text().rstrip("\r\n")
        except OSError as exc:
            raise UsageError(f"--replay-password-file {path} cannot be read ({exc.strerror or exc})") from None
        if not password:
            raise UsageError(f"--replay-password-file {path} is empty; put the Redis password in it")
    else:
        password = environ.get(PASSWORD_ENV, "")
        if not password:
            return url
    user = quote(parts.username, safe="") if parts.username else ""
    return parts._replace(netloc=f"{user}:{quote(password, safe='')}@{parts.netloc.rpartition('@')[2]}").geturl()


def check_replay(spec: str, run_id: str, cfg) -> None:
    """Before Ray starts or anything is written: the replay store answers, takes the password, has the
    database asked for, and has room for at least the observer's FIFO of frames. A refusal names
    --replay (with the password masked) and the fix."""
    from vgaifoso_core.replay import store_capacity

    from .replay import RedisStore, open_store
    from .replay.store import StoreError

    capacity = store_capacity(cfg)
    try:
        with open_store(spec, run_id, capacity) as store:
            if isinstance(store, RedisStore) and cfg.is_visual:
                store.check_room(capacity, cfg.env.frame_height * cfg.env.frame_width * 3)
    except (StoreError, ValueError) as exc:
        raise UsageError(f"--replay {inputs.redacted(spec)}: {exc}") from None


def cmd_train(args: argparse.Namespace) -> int:
    from .metrics import MetricsExporter

    if args.serial is None:  # not given: a new run goes on Ray, a resumed one on the engine it ran on
        args.serial = core_cli.resumed_engine(args) == "serial"
    if args.serial and args.replay:
        raise ValueError("--replay needs the Ray runtime: the --serial mode keeps its replay in the process; "
                         "drop one of the two")
    if args.replay_password_file and not args.replay:
        raise UsageError("--replay-password-file is the password of a --replay URL; give --replay too, or drop it")
    replay = replay_url(args.replay, args.replay_password_file, os.environ) if args.replay else None
    run_id = uuid.uuid4().hex[:12]
    cfg = core_cli.resolve_config(args)
    if args.out and not args.resume:
        inputs.output_folder("--out", args.out)
    if not args.serial:
        inputs.ray_address("--address" if args.address else "$RAY_ADDRESS", args.address or os.environ.get("RAY_ADDRESS"))
    if replay:
        check_replay(replay, run_id, cfg)
    exporter = MetricsExporter(run=run_id, algo=cfg.algo, env=cfg.env.id)
    try:
        port = exporter.start_http(args.metrics_host, args.metrics_port)
    except OSError as exc:  # port taken, privileged, or an address this machine does not have
        raise ValueError(f"cannot serve metrics on {args.metrics_host}:{args.metrics_port} ({exc.strerror or exc}): "
                         "choose another --metrics-port (0 picks a free one) or --metrics-host") from None
    core_cli._log(f"metrics on http://{args.metrics_host}:{port}/metrics (run {run_id})")
    try:
        if args.serial:
            return core_cli.cmd_train(args, listeners=[exporter.record_iteration])
        from .coordinator import RayEngine, RuntimeOptions

        runtime = RuntimeOptions(address=args.address or os.environ.get("RAY_ADDRESS"), replay=replay,
                                 workers=args.workers, envs_per_worker=args.envs_per_worker, run_id=run_id)
        return core_cli.cmd_train(args, engine_factory=functools.partial(RayEngine, runtime=runtime),
                                  listeners=[exporter.record_iteration], engine_kind="ray")
    finally:
        exporter.stop()


def build_parser() -> argparse.ArgumentParser:
    return core_cli.build_parser(extend=_service_commands)


def _service_commands(subcommands) -> None:
    """The Ray runtime's flags on `train`, and the `sweep` command."""
    train = subcommands.choices["train"]
    group = train.add_argument_group("runtime (Ray)")
    group.add_argument("--serial", action="store_true", default=None,
                       help="run in this one process, without Ray (a resumed run: as it ran before)")
    group.add_argument("--address", help="Ray cluster to join (default: $RAY_ADDRESS, else a local Ray)")
    group.add_argument("--replay", help="replay store: a redis://host:port/db URL (default: embedded); the password "
                                        f"comes from ${PASSWORD_ENV} or --replay-password-file")
    group.add_argument("--replay-password-file", metavar="FILE",
                       help=f"file holding the Redis password of --replay (instead of ${PASSWORD_ENV})")
    group.add_argument("--workers", type=inputs.integer(1, 4096), default=2, help="rollout worker actors")
    group.add_argument("--envs-per-worker", type=inputs.integer(1, 4096), default=2, help="envs stepped by each worker")
    group.add_argument("--metrics-host", default="127.0.0.1", help="Prometheus exporter address (loopback by default)")
    group.add_argument("--metrics-port", type=inputs.port_or_zero, default=0,
                       help="exporter port; 0 picks a free one and prints it")
    train.set_defaults(func=cmd_train)
    from . import sweep

    sweep.add_parser(subcommands)


def main(argv: list[str] | None = None) -> int:
    from .replay.store import StoreError

    try:
        return core_cli.main(argv, build=build_parser)
    except StoreError as exc:  # raised in a Ray actor, Ray's error is an instance of it too, with the original as cause
        print(f"vgaifoso: error: {getattr(exc, 'cause', None) or exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
