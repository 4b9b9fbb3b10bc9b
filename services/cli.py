"""The `vgaifoso` command: the core's commands, with `train` on Ray by default.

`vgaifoso train` starts a local Ray (or joins `--address` / $RAY_ADDRESS), runs rollout workers and
learner actors, serves Prometheus metrics, and writes the same run folder as the serial trainer.
`--serial` runs everything in this process (tests, debugging), and serves the same metrics.
"""

from __future__ import annotations

import argparse
import functools
import os
import sys
import uuid

from vgaifoso_core import cli as core_cli


def check_replay(spec: str, run_id: str, cfg) -> None:
    """Before Ray starts or anything is written: the replay store answers, takes the password, and has
    room for at least the observer's FIFO of frames (StoreError subclasses, whose messages name the fix)."""
    from .replay import RedisStore, open_store

    with open_store(spec, run_id, cfg.observer.fifo_capacity) as store:
        if isinstance(store, RedisStore) and cfg.is_visual:
            store.check_room(cfg.observer.fifo_capacity, cfg.env.frame_height * cfg.env.frame_width * 3)


def cmd_train(args: argparse.Namespace) -> int:
    from .metrics import MetricsExporter

    if args.serial is None:  # not given: a new run goes on Ray, a resumed one on the engine it ran on
        args.serial = core_cli.resumed_engine(args) == "serial"
    if args.serial and args.replay:
        raise ValueError("--replay needs the Ray runtime: the --serial mode keeps its replay in the process; "
                         "drop one of the two")
    if not 0 <= args.metrics_port <= 65535:
        raise ValueError(f"--metrics-port {args.metrics_port} is not a TCP port: "
                         "use 1 to 65535, or 0 to pick a free one")
    run_id = uuid.uuid4().hex[:12]
    cfg = core_cli.resolve_config(args)
    if args.replay and not args.serial:
        check_replay(args.replay, run_id, cfg)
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

        runtime = RuntimeOptions(address=args.address or os.environ.get("RAY_ADDRESS"), replay=args.replay,
                                 workers=args.workers, envs_per_worker=args.envs_per_worker, run_id=run_id)
        return core_cli.cmd_train(args, engine_factory=functools.partial(RayEngine, runtime=runtime),
                                  listeners=[exporter.record_iteration], engine_kind="ray")
    finally:
        exporter.stop()


def build_parser() -> argparse.ArgumentParser:
    parser = core_cli.build_parser()
    train = next(a for a in parser._subparsers._group_actions[0].choices.values() if a.prog.endswith(" train"))
    group = train.add_argument_group("runtime (Ray)")
    group.add_argument("--serial", action="store_true", default=None,
                       help="run in this one process, without Ray (a resumed run: as it ran before)")
    group.add_argument("--address", help="Ray cluster to join (default: $RAY_ADDRESS, else a local Ray)")
    group.add_argument("--replay", help="replay store: a redis://[:password@]host:port/db URL (default: embedded)")
    group.add_argument("--workers", type=int, default=2, help="rollout worker actors")
    group.add_argument("--envs-per-worker", type=int, default=2, help="envs stepped by each worker")
    group.add_argument("--metrics-host", default="127.0.0.1", help="Prometheus exporter address (loopback by default)")
    group.add_argument("--metrics-port", type=int, default=0, help="exporter port; 0 picks a free one and prints it")
    train.set_defaults(func=cmd_train)
    from . import sweep

    sweep.add_parser(parser._subparsers._group_actions[0])
    return parser


def main(argv: list[str] | None = None) -> int:
    from .replay.store import StoreError

    try:
        return core_cli.main(argv, build=build_parser)
    except StoreError as exc:  # raised in a Ray actor, Ray's error is an instance of it too, with the original as cause
        print(f"vgaifoso: error: {getattr(exc, 'cause', None) or exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
