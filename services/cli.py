"""The `vgaifoso` command: the core's commands, with `train` on Ray by default.

`vgaifoso train` starts a local Ray (or joins `--address` / $RAY_ADDRESS), runs rollout workers and
learner actors, serves Prometheus metrics, and writes the same run folder as the serial trainer.
`--serial` runs everything in this process (tests, debugging), and serves the same metrics.
"""

from __future__ import annotations

import argparse
import functools
import os
import uuid

from vgaifoso_core import cli as core_cli


def cmd_train(args: argparse.Namespace) -> int:
    from .metrics import MetricsExporter

    run_id = uuid.uuid4().hex[:12]
    cfg = core_cli.resolve_config(args)
    exporter = MetricsExporter(run=run_id, algo=cfg.algo, env=cfg.env.id)
    port = exporter.start_http(args.metrics_host, args.metrics_port)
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
    group.add_argument("--serial", action="store_true", help="run in this one process, without Ray")
    group.add_argument("--address", help="Ray cluster to join (default: $RAY_ADDRESS, else a local Ray)")
    group.add_argument("--replay", help="replay store: a redis://[:password@]host:port/db URL (default: embedded)")
    group.add_argument("--workers", type=int, default=2, help="rollout worker actors")
    group.add_argument("--envs-per-worker", type=int, default=2, help="envs stepped by each worker")
    group.add_argument("--metrics-host", default="127.0.0.1", help="Prometheus exporter address (loopback by default)")
    group.add_argument("--metrics-port", type=int, default=0, help="exporter port; 0 picks a free one and prints it")
    train.set_defaults(func=cmd_train)
    return parser


def main(argv: list[str] | None = None) -> int:
    return core_cli.main(argv, build=build_parser)


if __name__ == "__main__":
    raise SystemExit(main())
