"""Bad input, refused the same way everywhere: one `vgaifoso: error:` line that names the problem and
the fix, exit status 2, no traceback, and nothing written or overwritten.

Every case runs the real `vgaifoso` command in a subprocess, on real files (demos recorded from the
shipped expert, a run folder written by a real tiny run) and real redis-server processes. The harness
snapshots the case's folder, the cache and the shared inputs (names, sizes, mtimes) before and after: a
refusal that leaves a half-made run folder or touches an existing one fails, whatever its message says.

Corrupt records inside Redis are not a refusal but a skip: the last test checks that a learner's
iteration over a store holding garbage and wrong-schema records goes on, and that they are counted.
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import pickle
import shlex
import shutil
import socket
import subprocess
import sys
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import msgpack
import numpy as np
import pytest
from conftest import heavy_libraries_loaded_by, tiny_config
from replay_fixtures import RedisLauncher, redis_launcher, redis_server  # noqa: F401  (pytest fixtures)
from replay_helpers import PASSWORD, free_port

REPO = Path(__file__).resolve().parents[2]

TINY_CONFIG = """\
seed = 3
num_demos = 1
eval_episodes = 1
[env]
num_envs = 2
[ppo]
rollout_steps = 64
minibatches = 4
epochs = 1
[observer]
minibatches_per_epoch = 1
batch_size = 32
fifo_capacity = 512
expert_transitions_per_iteration = 64
analysis_frames = 32
[discriminator]
batch_size = 32
epochs = 1
"""
"""Two iterations of 128 steps: what a case needs to get as far as training would start."""

TRAIN = ("train", "--serial", "--algo", "vgaifo-so", "--env", "InvertedPendulum-v5", "--config", "{config}",
         "--demos", "{demos}", "--total-steps", "256", "--out", "{out}")
"""A valid serial run; each case swaps in one bad piece."""
RAY_TRAIN = tuple(a for a in TRAIN if a != "--serial") + ("--workers", "1", "--envs-per-worker", "1")
RESUME = ("train", "--serial", "--resume", "{run}")


def vgaifoso(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.cli", *args], capture_output=True, text=True, cwd=REPO,
                          timeout=300)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory, ip_demos) -> Path:
    """A finished run folder of a real (serial, non-visual, two-iteration) GAIfO run."""
    root = tmp_path_factory.mktemp("tiny-run")
    (root / "c.toml").write_text(TINY_CONFIG)
    proc = vgaifoso("train", "--serial", "--algo", "gaifo", "--env", "InvertedPendulum-v5", "--config",
                    str(root / "c.toml"), "--demos", str(ip_demos), "--total-steps", "256", "--out", str(root / "run"))
    assert proc.returncode == 0, proc.stderr[-3000:]
    return root / "run"


@dataclass
class Bench:
    """What a case's `prepare` may use: its own folder, the good inputs, Redis servers on demand."""

    tmp: Path
    demos: Path
    tiny_run: Path
    request: pytest.FixtureRequest
    checks: list[Callable[[], None]] = field(default_factory=list)  # more assertions, after the command
    cleanups: list[Callable[[], object]] = field(default_factory=list)  # then these (close, stop)

    def copy_run(self) -> Path:
        run = self.tmp / "run"
        shutil.copytree(self.tiny_run, run)
        return run

    def launcher(self) -> RedisLauncher:
        return self.request.getfixturevalue("redis_launcher")

    def write(self, name: str, data: bytes | str) -> Path:
        path = self.tmp / name
        path.write_bytes(data) if isinstance(data, bytes) else path.write_text(data)
        return path


# -- preparing the bad input ---------------------------------------------------------------------


def nothing(b: Bench) -> dict[str, str]:
    return {}


def truncated_demos(b: Bench) -> dict[str, str]:
    data = b.demos.read_bytes()
    return {"demos": str(b.write("demos.npz", data[: len(data) // 2]))}


def garbage_demos(b: Bench) -> dict[str, str]:
    return {"demos": str(b.write("demos.npz", np.random.default_rng(0).bytes(4096)))}


def tampered_demos(b: Bench) -> dict[str, str]:
    """A well-formed npz whose frames differ in one byte from what the metadata's checksum says."""
    with np.load(b.demos, allow_pickle=False) as npz:
        arrays = {k: npz[k].copy() for k in npz.files}
    arrays["frames"][0, 0, 0, 0] ^= 0xFF
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)
    return {"demos": str(b.write("demos.npz", buffer.getvalue()))}


def small_frame_demos(b: Bench) -> dict[str, str]:
    """The same episodes saved as 32x32 demos (every other pixel), by the real writer."""
    from vgaifoso_core.demos import load_demo_video, save_demos

    video = load_demo_video(b.demos)
    small = dataclasses.replace(video, frames=np.ascontiguousarray(video.frames[:, ::2, ::2]), frame_height=32,
                                frame_width=32, source=None)
    return {"demos": str(save_demos(b.tmp / "demos32.npz", small))}


def config_file(old: str, new: str) -> Callable[[Bench], dict[str, str]]:
    """The tiny config with `old` replaced by `new`."""
    assert old in TINY_CONFIG

    def prepare(b: Bench) -> dict[str, str]:
        return {"config": str(b.write("bad.toml", TINY_CONFIG.replace(old, new, 1)))}
    return prepare


def run_folder(b: Bench) -> dict[str, str]:
    return {"run": str(b.copy_run())}


def run_on_other_demos(b: Bench) -> dict[str, str]:
    """The run's demos path now holds another valid recording (one pixel changed, saved by the real
    writer): as after recording the cache again on another machine or renderer."""
    from vgaifoso_core.demos import load_demo_video, save_demos

    run = b.copy_run()
    video = load_demo_video(b.demos)
    frames = video.frames.copy()
    frames[0, 0, 0, 0] ^= 0xFF
    other = save_demos(b.tmp / "other.npz", dataclasses.replace(video, frames=frames, source=None))
    info = json.loads((run / "run.json").read_text())
    (run / "run.json").write_text(json.dumps({**info, "demos": str(other)}) + "\n")
    return {"run": str(run)}


def truncated_checkpoint(b: Bench) -> dict[str, str]:
    run = b.copy_run()
    data = (run / "checkpoint.pt").read_bytes()
    (run / "checkpoint.pt").write_bytes(data[: len(data) // 3])
    return {"run": str(run)}


def foreign_checkpoint(b: Bench) -> dict[str, str]:
    """A readable checkpoint of another kind (the run's policy.pt) where the training checkpoint belongs."""
    run = b.copy_run()
    shutil.copyfile(run / "policy.pt", run / "checkpoint.pt")
    return {"run": str(run)}


def foreign_policy(b: Bench) -> dict[str, str]:
    """The training checkpoint where the policy file belongs: `vgaifoso eval` must refuse it."""
    run = b.copy_run()
    shutil.copyfile(run / "checkpoint.pt", run / "policy.pt")
    return {"run": str(run)}


def not_a_run(b: Bench) -> dict[str, str]:
    (b.tmp / "notes").mkdir()
    b.write("notes/readme.txt", "not a run\n")
    return {"run": str(b.tmp / "notes")}


def unreachable_redis(b: Bench) -> dict[str, str]:
    return {"url": f"redis://:{PASSWORD}@127.0.0.1:{free_port()}/0"}


def wrong_password(b: Bench) -> dict[str, str]:
    server = b.request.getfixturevalue("redis_server")
    return {"url": f"redis://:wrong@127.0.0.1:{server.port}/0"}


def full_redis(b: Bench) -> dict[str, str]:
    """A server whose maxmemory (2 MB) cannot take the run's FIFO (512 frames of 64x64x3, 6 MB)."""
    server = b.launcher().start(maxmemory="2mb")
    b.checks.append(lambda: nothing_stored(server.url))
    b.cleanups.append(server.stop)
    return {"url": server.url}


def nothing_stored(url: str) -> None:
    import redis

    with redis.Redis.from_url(url) as client:
        assert client.dbsize() == 0, "a refused run left keys in Redis"


class Planted:
    """What an attacker puts in a file: unpickling it runs a shell command (here, one that makes a
    marker file, which the case's check then looks for)."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {shlex.quote(str(self.marker))}",)


def never_ran(b: Bench) -> Planted:
    """A payload for the case's files, and a check (after the command) that it did not run."""
    payload = Planted(b.tmp / "payload-ran")

    def check() -> None:
        assert not payload.marker.exists(), f"the payload planted in {b.tmp} ran"
    b.checks.append(check)
    return payload


def pickled_checkpoint(b: Bench) -> dict[str, str]:
    """checkpoint.pt replaced by a torch.save of a tree with an object in it (a GLOBAL os.system)."""
    import torch

    run = b.copy_run()
    torch.save({"config": {}, "iteration": 1, "wall_time_s": 0.0, "engine": "serial", "x": never_ran(b)},
               run / "checkpoint.pt")
    return {"run": str(run)}


def pickled_policy(b: Bench) -> dict[str, str]:
    """policy.pt replaced by a plain pickle stream (what pickle.dump writes, no torch zip)."""
    run = b.copy_run()
    (run / "policy.pt").write_bytes(pickle.dumps(never_ran(b), protocol=4))
    return {"run": str(run)}


def pickled_demos(b: Bench) -> dict[str, str]:
    return {"demos": str(b.write("demos.npz", pickle.dumps(never_ran(b), protocol=2)))}


def object_array_demos(b: Bench) -> dict[str, str]:
    """A real npz whose frames member is an object array (np.save pickles it)."""
    with np.load(b.demos, allow_pickle=False) as npz:
        arrays = {k: npz[k].copy() for k in npz.files}
    arrays["frames"] = np.array([never_ran(b)], dtype=object)
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return {"demos": str(b.write("demos.npz", buffer.getvalue()))}


def a_file(b: Bench) -> dict[str, str]:
    return {"file": str(b.write("a-file", "not a folder\n"))}


def run_and_file(b: Bench) -> dict[str, str]:
    return {**run_folder(b), **a_file(b)}


def existing_recording(b: Bench) -> dict[str, str]:
    return {"file": str(b.write("old.npz", b"an earlier recording"))}


def folder_named_npz(b: Bench) -> dict[str, str]:
    (b.tmp / "dir.npz").mkdir()
    return {"file": str(b.tmp / "dir.npz")}


def sweep_spec(root: str, extra: str = "") -> Callable[[Bench], dict[str, str]]:
    """A valid one-run sweep spec whose root is `root`, with the top-level lines `extra` ({tmp} and {file}
    filled in in both)."""

    def prepare(b: Bench) -> dict[str, str]:
        values = {"tmp": str(b.tmp), **a_file(b)}
        spec = f'root = "{root.format(**values)}"\nalgos = ["gaifo"]\nenvs = ["InvertedPendulum-v5"]\n' \
               'num_demos = [1]\ntotal_steps = 256\n' + extra.format(**values)
        return {**values, "spec": str(b.write("spec.toml", spec))}
    return prepare


def redis_db(index: str) -> Callable[[Bench], dict[str, str]]:
    """The shared test server's URL, with database `index` (redis-server has 16 by default)."""

    def prepare(b: Bench) -> dict[str, str]:
        server = b.request.getfixturevalue("redis_server")
        return {"url": f"redis://:{PASSWORD}@127.0.0.1:{server.port}/{index}"}
    return prepare


def port_free(b: Bench) -> dict[str, str]:
    return {"port": str(free_port())}


def port_in_use(b: Bench) -> dict[str, str]:
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    sock.listen()
    b.cleanups.append(sock.close)
    return {"port": str(sock.getsockname()[1])}


# -- the table -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Case:
    name: str
    prepare: Callable[[Bench], dict[str, str]]
    argv: tuple[str, ...]  # after `vgaifoso`; {placeholders} from the harness and from prepare
    expect: tuple[str, ...]  # fragments of the error line: the problem, and the fix where there is one
    absent: tuple[str, ...] = ()  # fragments that must not be anywhere on stderr (a wrong fix, work done)


def swap(base: tuple[str, ...], **flags: str) -> tuple[str, ...]:
    """`base` with the values of some flags replaced (or appended): swap(TRAIN, env="Hopper-v5")."""
    argv = list(base)
    for name, value in flags.items():
        flag = "--" + name.replace("_", "-")
        if flag in argv:
            argv[argv.index(flag) + 1] = value
        else:
            argv += [flag, value]
    return tuple(argv)


RECORD_FIX = "record the demos again with `vgaifoso demos record"
RECORD = ("demos", "record", "--env", "InvertedPendulum-v5", "--episodes", "1", "--out", "{tmp}/new.npz")
EVAL = ("eval", "{run}", "--episodes", "1")
REPORT = ("report", "{run}", "--out", "{tmp}/report")
PICKLE = ("holds pickled objects", "so it was refused and nothing in it ran")
RENDERED = ("recording",)  # demos record's log line once it renders: a refusal must come before it

CASES = [
    Case("demos-missing", nothing, swap(TRAIN, demos="{tmp}/absent.npz"), ("does not exist", RECORD_FIX)),
    Case("demos-truncated", truncated_demos, TRAIN, ("is corrupt or truncated", "restore it from a copy", RECORD_FIX)),
    Case("demos-garbage", garbage_demos, TRAIN, ("is corrupt or truncated", RECORD_FIX)),
    Case("demos-tampered", tampered_demos, TRAIN, ("fails its checksum", RECORD_FIX)),
    Case("demos-other-env", nothing, swap(TRAIN, env="InvertedDoublePendulum-v5"),
         ("recorded for InvertedPendulum-v5 but this run is on InvertedDoublePendulum-v5",
          "vgaifoso demos record --env InvertedDoublePendulum-v5")),
    Case("demos-other-frame-size", small_frame_demos, TRAIN,
         ("has 32x32 frames but this run renders 64x64", "set them to 32x32 or record demos at 64x64")),
    Case("demos-other-stack", config_file("[env]\n", "[env]\nframe_stack = 4\n"), TRAIN,
         ("recorded with frame stack 3 but this run uses 4", "set env.frame_stack = 3 or record demos")),
    Case("unknown-env", nothing, swap(TRAIN, env="InvertedPendulum-v9"),
         ("unknown env id 'InvertedPendulum-v9'", "registered MuJoCo env ids", "InvertedPendulum-v5")),
    Case("config-unknown-key", config_file("[ppo]\n", "[ppo]\nlearning_rat = 0.1\n"), TRAIN,
         ("unknown config key 'ppo.learning_rat'", "valid keys here", "ppo.learning_rate")),
    Case("config-ill-typed", config_file("epochs = 1\n[observer]", 'epochs = "two"\n[observer]'), TRAIN,
         ("config key 'ppo.epochs' must be an integer", "got str 'two'")),
    Case("config-not-toml", config_file("seed = 3", "seed = = 3"), TRAIN, ("bad.toml is not valid TOML",)),
    Case("set-unknown-key", nothing, TRAIN + ("--set", "ppo.learning_rat=0.1"),
         ("unknown config key 'ppo.learning_rat'", "valid keys here", "ppo.learning_rate")),
    Case("set-ill-typed", nothing, TRAIN + ("--set", "ppo.epochs=two"),
         ("config key 'ppo.epochs' must be an integer", "got str 'two'")),
    Case("set-out-of-range", nothing, TRAIN + ("--set", "ppo.gamma=1.5"), ("ppo.gamma",)),
    Case("set-without-value", nothing, TRAIN + ("--set", "ppo.epochs"),
         ("argument --set: expected KEY=VALUE", "ppo.init_log_std=-0.5")),
    Case("set-value-on-a-section", nothing, TRAIN + ("--set", "ppo=1"), ("config key 'ppo' must be a table",)),
    Case("set-section-and-value", nothing, TRAIN + ("--set", "ppo.gamma=0.9", "--set", "ppo.gamma.x=1"),
         ("config key 'ppo.gamma' is given a value and keys below it",)),
    Case("checkpoint-truncated", truncated_checkpoint, RESUME,
         ("checkpoint.pt is corrupt or truncated", "resume from an earlier checkpoint or start a new run")),
    Case("checkpoint-foreign", foreign_checkpoint, RESUME,
         ("checkpoint.pt is not a file of the expected kind", "resume from an earlier checkpoint or start a new run")),
    Case("resume-not-a-run", not_a_run, RESUME, ("not a run folder", "drop --resume to start a new run")),
    Case("resume-other-algo", run_folder, RESUME + ("--algo", "vgaifo-so"),
         ("that run is algo gaifo, not vgaifo-so", "drop --algo or start a new run")),
    Case("resume-other-env", run_folder, RESUME + ("--env", "InvertedDoublePendulum-v5"),
         ("that run is env InvertedPendulum-v5, not InvertedDoublePendulum-v5", "drop --env")),
    Case("resume-serial-run-with-redis", run_folder, ("train", "--resume", "{run}", "--replay", "redis://:pw@127.0.0.1:1/0"),
         ("--replay needs the Ray runtime", "drop one of the two")),
    Case("resume-new-seed", run_folder, RESUME + ("--seed", "5"),
         ("--seed cannot change a run that exists", "start a new run with --out")),
    Case("resume-set", run_folder, RESUME + ("--set", "ppo.gamma=0.9"),
         ("--set cannot change a run that exists", "start a new run with --out")),
    Case("resume-other-demos", run_on_other_demos, RESUME,
         ("is not the recording this run started with", "put that recording back there, or start a new run")),
    Case("resume-fewer-steps", run_folder, RESUME + ("--total-steps", "128"),
         ("that run has 256 env steps already", "pass a larger total or drop --total-steps")),
    Case("redis-unreachable", unreachable_redis, RAY_TRAIN + ("--replay", "{url}"),
         ("cannot reach Redis at 127.0.0.1:", "check that the server is running")),
    Case("redis-wrong-password", wrong_password, RAY_TRAIN + ("--replay", "{url}"),
         ("--replay redis://:***@", "refused the credentials", "VGAIFOSO_REDIS_PASSWORD or --replay-password-file")),
    Case("redis-full", full_redis, RAY_TRAIN + ("--replay", "{url}"),
         ("MiB free under its maxmemory", "raise the server's maxmemory or lower the replay capacity")),
    Case("port-above-65535", nothing, swap(TRAIN, metrics_port="70000"),
         ("argument --metrics-port: 70000 is not a TCP port", "use 1 to 65535, or 0 to pick a free one")),
    Case("port-negative", nothing, swap(TRAIN, metrics_port="-1"), ("argument --metrics-port: -1 is not a TCP port",)),
    Case("port-in-use", port_in_use, swap(TRAIN, metrics_port="{port}"),
         ("cannot serve metrics on 127.0.0.1:", "choose another --metrics-port")),
    Case("serial-with-redis", nothing, TRAIN + ("--replay", "redis://:pw@127.0.0.1:1/0"),
         ("--replay needs the Ray runtime", "drop one of the two")),
    Case("eval-foreign-policy", foreign_policy, ("eval", "{run}"),
         ("is not a file of the expected kind", "evaluate another run, or train this one again"),
         absent=("earlier checkpoint",)),
    # pickled objects in any file a command reads: refused as such, never "corrupt", never run
    Case("checkpoint-pickle", pickled_checkpoint, RESUME, (*PICKLE, "the global posix.system"),
         absent=("corrupt", "earlier checkpoint")),
    Case("eval-policy-pickle", pickled_policy, EVAL, (*PICKLE, "a pickle stream"),
         absent=("corrupt", "earlier checkpoint")),
    Case("demos-pickle", pickled_demos, TRAIN, (*PICKLE, RECORD_FIX), absent=("corrupt",)),
    Case("demos-object-array", object_array_demos, TRAIN, (*PICKLE, "object array 'frames'"), absent=("corrupt",)),
    # paths: a file where a folder belongs and the reverse, before anything is made
    Case("out-is-a-file", a_file, swap(TRAIN, out="{file}"), ("--out", "is a file, not a folder")),
    Case("out-under-a-file", a_file, swap(TRAIN, out="{file}/run"), ("--out", "is a file, not a folder",
                                                                      "choose a path under a folder")),
    Case("ray-out-is-a-file", a_file, swap(RAY_TRAIN, out="{file}"), ("--out", "is a file, not a folder")),
    Case("config-is-a-folder", nothing, swap(TRAIN, config="{tmp}"), ("config file", "is a folder")),
    Case("demos-is-a-folder", nothing, swap(TRAIN, demos="{tmp}"), ("is not a file",)),
    Case("expert-out-is-a-file", a_file, ("expert", "train", "--env", "InvertedPendulum-v5", "--total-steps", "256",
                                          "--out", "{file}"), ("--out", "is a file, not a folder")),
    Case("report-out-is-a-file", run_and_file, swap(REPORT, out="{file}"), ("--out", "is a file, not a folder")),
    Case("record-out-suffix", nothing, swap(RECORD, out="{tmp}/new.mp4"), ("--out", "must end in .npz"),
         absent=RENDERED),
    Case("record-out-exists", existing_recording, swap(RECORD, out="{file}"), ("already exists", "--overwrite"),
         absent=RENDERED),
    Case("record-out-is-a-folder", folder_named_npz, swap(RECORD, out="{file}"), ("--out", "is a folder"),
         absent=RENDERED),
    Case("record-out-under-a-file", a_file, swap(RECORD, out="{file}/new.npz"), ("--out", "is a file, not a folder"),
         absent=RENDERED),
    Case("sweep-spec-is-a-folder", nothing, ("sweep", "--dry-run", "{tmp}"), ("sweep spec", "is a folder")),
    Case("sweep-root-is-a-file", sweep_spec("{file}"), ("sweep", "--dry-run", "{spec}"),
         ("key 'root'", "is a file, not a folder")),
    Case("sweep-archives-hold-no-archive", sweep_spec("{tmp}/sweep", 'archives = ["{tmp}"]\n'),
         ("sweep", "--dry-run", "{spec}"), ("key 'archives'", "holds no report archive (no report_archive.json")),
    # numbers: types, ranges, finiteness, on the flags and in config files
    Case("total-steps-negative", nothing, swap(TRAIN, total_steps="-5"),
         ("argument --total-steps: -5 is out of range: use 1 to",)),
    Case("seed-not-an-integer", nothing, swap(TRAIN, seed="1.5"), ("argument --seed: '1.5' is not an integer",)),
    Case("seed-beyond-32-bits", nothing, swap(TRAIN, seed=str(2**40)), ("argument --seed:", "use 0 to 4294967295")),
    Case("num-demos-zero", nothing, swap(TRAIN, num_demos="0"), ("argument --num-demos: 0 is out of range",)),
    Case("workers-zero", nothing, swap(RAY_TRAIN, workers="0"), ("argument --workers: 0 is out of range",)),
    Case("envs-per-worker-huge", nothing, swap(RAY_TRAIN, envs_per_worker="100000"),
         ("argument --envs-per-worker: 100000 is out of range",)),
    Case("port-not-a-number", nothing, swap(TRAIN, metrics_port="http"), ("argument --metrics-port: 'http' is not a TCP port",)),
    Case("eval-noise-nan", run_folder, EVAL + ("--noise-scale", "nan"), ("argument --noise-scale: nan is not a finite",)),
    Case("eval-noise-negative", run_folder, EVAL + ("--noise-scale", "-1"), ("argument --noise-scale: -1 is out of range",)),
    Case("eval-episodes-zero", run_folder, swap(EVAL, episodes="0"), ("argument --episodes: 0 is out of range",)),
    Case("report-target-inf", run_folder, REPORT + ("--target", "inf"), ("argument --target: inf is not a finite",)),
    Case("record-frame-size-tiny", nothing, RECORD + ("--frame-size", "8"), ("argument --frame-size: 8 is out of range",),
         absent=RENDERED),
    Case("record-episodes-negative", nothing, swap(RECORD, episodes="-3"), ("argument --episodes: -3 is out of range",)),
    Case("sweep-parallel-zero", sweep_spec("{tmp}/sweep"), ("sweep", "--dry-run", "--parallel", "0", "{spec}"),
         ("argument --parallel: 0 is out of range",)),
    Case("config-nan", config_file("[ppo]\n", "[ppo]\nclip_coef = nan\n"), TRAIN,
         ("config key 'ppo.clip_coef' must be a finite number in (0, 10]", "got nan")),
    Case("config-inf", config_file("[observer]\n", "[observer]\nlearning_rate = inf\n"), TRAIN,
         ("config key 'observer.learning_rate' must be a finite number", "got inf")),
    Case("config-negative", config_file("epochs = 1\n[observer]", "epochs = -1\n[observer]"), TRAIN,
         ("config key 'ppo.epochs' must be a finite number in [1, 10000]", "got -1")),
    Case("config-huge-frames", config_file("[env]\n", "[env]\nframe_height = 100000\n"), TRAIN,
         ("config key 'env.frame_height' must be a finite number in [16, 2048]",)),
    Case("config-unordered", config_file("[observer]\n", "[observer]\naugment_shift = 40\n"), TRAIN,
         ("config key 'observer.augment_shift' must be under half the frame size",)),
    # Redis URLs: every part checked, each message naming --replay, the password masked
    Case("redis-port-out-of-range", nothing, RAY_TRAIN + ("--replay", f"redis://:{PASSWORD}@127.0.0.1:99999/0"),
         ("--replay redis://:***@127.0.0.1:99999/0", "Port out of range", "a port of 1 to 65535")),
    Case("redis-port-not-a-number", nothing, RAY_TRAIN + ("--replay", "redis://127.0.0.1:sixty/0"),
         ("--replay redis://127.0.0.1:sixty/0", "a port of 1 to 65535")),
    Case("redis-not-a-redis-url", nothing, RAY_TRAIN + ("--replay", "http://127.0.0.1:6379/0"),
         ("--replay http://127.0.0.1:6379/0: not a Redis URL",)),
    Case("redis-db-not-an-index", nothing, RAY_TRAIN + ("--replay", "redis://127.0.0.1:1/zero"),
         ("--replay", "database 'zero' is not an index",)),
    Case("redis-db-the-server-lacks", redis_db("99"), RAY_TRAIN + ("--replay", "{url}"),
         ("--replay redis://:***@127.0.0.1:", "has no database 99", "use an index the server has")),
    Case("redis-password-file-missing", nothing,
         RAY_TRAIN + ("--replay", "redis://127.0.0.1:1/0", "--replay-password-file", "{tmp}/absent"),
         ("--replay-password-file", "cannot be read")),
    Case("ray-address-nothing-listens", port_free, swap(RAY_TRAIN, address="127.0.0.1:{port}"),
         ("--address 127.0.0.1:", "nothing answers there", "leave --address out for a local Ray")),
    Case("ray-address-not-host-port", nothing, swap(RAY_TRAIN, address="ray-head"),
         ("--address ray-head: not a host:port address",)),
    Case("redis-password-file-alone", nothing, RAY_TRAIN + ("--replay-password-file", "{config}"),
         ("--replay-password-file is the password of a --replay URL",)),
]


def snapshot(*roots: Path) -> dict[str, tuple[int, int]]:
    """Every file and folder under the roots: path -> (size, mtime in ns)."""
    out = {}
    for root in roots:
        for dirpath, dirnames, filenames in os.walk(root):
            for name in dirnames + filenames:
                path = Path(dirpath, name)
                st = path.lstat()
                out[str(path)] = (st.st_size if name in filenames else 0, st.st_mtime_ns)
    return out


def check_refusal(case: Case, proc: subprocess.CompletedProcess, argv: list[str], out: Path,
                  before: dict, after: dict) -> str | None:
    """What is wrong with how the command refused the case's input, or None."""
    shown = f"argv: {argv}\nstderr:\n{proc.stderr[-2000:]}"
    lines = proc.stderr.strip().splitlines()
    last = lines[-1] if lines else ""
    problems = [
        (proc.returncode == 2, f"exit status {proc.returncode}, not 2"),
        ("Traceback" not in proc.stderr, "a traceback"),
        (last.startswith("vgaifoso: error: "), "the last stderr line is not `vgaifoso: error: ...`"),
        *((fragment in last, f"{fragment!r} not in the error line") for fragment in case.expect),
        *((fragment not in proc.stderr, f"{fragment!r} on stderr") for fragment in case.absent),
        (PASSWORD not in proc.stderr, "the Redis password on stderr"),
        (proc.stdout == "", "output on stdout (a summary of a run that did not happen?)"),
        (not out.exists(), f"{out} was created"),
        (after == before, f"files changed: {sorted(set(after.items()) ^ set(before.items()))[:4]}"),
    ]
    wrong = [why for ok, why in problems if not ok]
    return f"{case.name}: {'; '.join(wrong)}\n{shown}" if wrong else None


def test_the_command_line_refuses_without_loading_torch():
    """The command line loads torch, MuJoCo, Gymnasium and Ray only where a command needs them, so a
    refusal that needs none of them (a bad flag, a missing file) takes under a second, not several."""
    assert heavy_libraries_loaded_by("services.cli", {"torch", "mujoco", "ray", "gymnasium"}) == []


def test_bad_input_is_refused_with_one_clear_line(tmp_path, ip_demos, tiny_run, private_cache, request):
    """Every case of CASES: the real command refuses it cleanly. The commands run a few at a time
    (each spends seconds importing torch); preparing and checking stay in this thread."""
    benches, argvs, skipped = {}, {}, []
    shared = (private_cache, ip_demos.parent, tiny_run)  # read by the cases, written by none
    try:
        for case in CASES:
            folder = tmp_path / case.name
            folder.mkdir()
            (folder / "c.toml").write_text(TINY_CONFIG)
            bench = benches[case.name] = Bench(folder, ip_demos, tiny_run, request)
            values = {"tmp": str(folder), "demos": str(ip_demos), "config": str(folder / "c.toml"),
                      "out": str(folder / "out")}
            try:
                values.update(case.prepare(bench))
            except pytest.skip.Exception as why:  # no redis-server here: the other cases still run
                skipped.append(f"{case.name} ({why})")
                continue
            argvs[case.name] = [arg.format(**values) for arg in case.argv]
        before = {name: snapshot(tmp_path / name, *shared) for name in argvs}
        with ThreadPoolExecutor(max_workers=6) as pool:
            procs = dict(zip(argvs, pool.map(lambda argv: vgaifoso(*argv), argvs.values())))
        for bench in benches.values():
            for check in bench.checks:
                check()
    finally:
        for bench in benches.values():
            for cleanup in bench.cleanups:
                cleanup()
    failures = [check_refusal(case, procs[case.name], argvs[case.name], tmp_path / case.name / "out",
                              before[case.name], snapshot(tmp_path / case.name, *shared))
                for case in CASES if case.name in argvs]
    failures = [f for f in failures if f]
    assert not failures, f"{len(failures)} of {len(argvs)} cases:\n\n" + "\n\n".join(failures)
    if skipped:
        pytest.skip(f"{len(argvs)} cases passed; not run: {', '.join(skipped)}")


def test_resume_with_a_larger_total_trains_the_finished_run_on(tmp_path, tiny_run):
    """The good twin of resume-fewer-steps: a finished 256-step run resumed to 512 continues its
    counters and its curve (each iteration once), records the new total in its config, and warns
    that PPO's annealed learning rate jumps back up. No
    --serial: a resumed run goes on with the engine it ran on (this one serial, so no Ray starts)."""
    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    proc = vgaifoso("train", "--resume", str(run), "--total-steps", "512")
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows] == [1, 2, 3, 4] and rows[-1]["env_steps"] == 512
    assert json.loads((run / "summary.json").read_text())["env_steps"] == 512
    assert "total_steps = 512" in (run / "config.toml").read_text()
    # 2 of 2 iterations done, now 2 of 4: the annealed rate jumps from 0 back to half its start, said once
    assert proc.stderr.count("warning: PPO's learning rate") == 1 and "(50% of its start)" in proc.stderr


def test_corrupt_records_in_redis_are_skipped_and_counted_and_the_iteration_goes_on(redis_server, ip_demos):
    """Garbage bytes and a newer schema under a record's key: the observer learner's mirror skips them
    (never raises) as it copies the history in, an iteration still scores every transition, and the
    counter the exporter serves adds up the skips of both learners' store clients (in Ray each learner
    actor opens the store itself)."""
    from services.coordinator import assemble
    from services.metrics import REPLAY_RECORDS_REJECTED_TOTAL, MetricsExporter
    from services.replay import RedisStore
    from services.rollout_worker import RolloutWorker
    from test_rollout_worker import split_learners

    cfg = tiny_config("vgaifo-so")
    run_id = f"corrupt-{os.getpid()}"
    stores = [RedisStore(redis_server.url, run_id, 10_000) for _ in range(3)]  # worker's, observer's, reward's
    writer, observer_store, reward_store = stores
    try:
        worker = RolloutWorker(0, cfg, writer, run_id=run_id, seed=0)
        older = worker.collect(64)
        part = worker.collect(64)  # this iteration's batch; the older records are history the observer samples
        # Corrupt a third of the history, but no record this iteration's stacks start from: an unreadable
        # newest frame of the batch cannot be scored (the mirror refuses it), unlike a sample's record.
        needed = set(part.keys_t) | set(part.keys_t1)
        history = sorted(set(older.keys_t1) - needed)[::3]
        assert len(history) >= 40
        with redis_server.client() as raw:
            for i, (episode_id, t) in enumerate(history):
                key = f"vgaifoso:{{{run_id}}}:rec:{episode_id}:{t}"
                if i % 2:
                    raw.set(key, b"\xc1garbage" + bytes(64))
                else:
                    table = msgpack.unpackb(raw.get(key))
                    table["schema"] += 1  # a record of a newer writer
                    raw.set(key, msgpack.packb(table, use_bin_type=True))
        observer, learner = split_learners(cfg, part, ip_demos, observer_store, reward_store)
        assert observer.mirror.ingest(older.keys_new) == older.records_written - len(history)  # skipped
        _, transitions = assemble([part])
        frames = observer.ingest(transitions.keys_new, transitions.keys_t, transitions.keys_t1)
        rewards, metrics = learner.update_and_reward(transitions, frames)
        assert rewards.shape == (64 * cfg.env.num_envs,) and np.all(np.isfinite(rewards))
        assert observer_store.rejected_count == len(history)  # each read once, when the mirror copied it
        assert metrics["replay_rejected_records"] == observer_store.rejected_count + reward_store.rejected_count
        assert "observer_replay_rejected_records" not in metrics  # folded into the one counter
        exporter = MetricsExporter(run=run_id, algo=cfg.algo, env=cfg.env.id)
        exporter.record_iteration(metrics)
        served = exporter.registry.get_sample_value(REPLAY_RECORDS_REJECTED_TOTAL,
                                                    {"run": run_id, "algo": cfg.algo, "env": cfg.env.id})
        assert served == metrics["replay_rejected_records"] > 0
        # still held, never half-read: each one reads as absent, and is counted once more
        assert len(writer) == older.records_written + part.records_written
        assert writer.get_records(history) == [None] * len(history) and writer.rejected_count == len(history)
    finally:
        writer.clear()
        for store in stores:
            store.close()
