"""The Redis password travels by environment or file, never by argv or a log.

The end-to-end test submits a real job with `python -m services.submit` to a private Ray head whose
environment holds VGAIFOSO_REDIS_PASSWORD, against a real redis-server that requires that password;
the job's `--replay` URL carries none. While the job runs, a thread reads the command line of every
process on the machine (Ray's workers, the job's driver, `ray job submit`, the submitter); after it,
every file of the head's session (the job's driver log included) and of the run folder, what the
submitter printed, and the job API's record of the job are searched for the password. Each search
must be shown to have seen what it claims to (the driver's argv, its log), or it could pass by
looking nowhere; and each must find the password where the test plants it on purpose (the argv of
a process of its own, a file of its own), or it could pass by not recognizing it.
"""

from __future__ import annotations

import json
import os
import secrets
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from ray_head import running_head
from replay_fixtures import redis_launcher  # noqa: F401  (pytest fixture)
from test_ray_job_submit import run_submit, summary_line

from services.cli import replay_url
from vgaifoso_core.inputs import PASSWORD_ENV, UsageError


class ArgvSampler(threading.Thread):
    """Every distinct command line of every process readable in /proc, sampled every 50 ms."""

    def __init__(self) -> None:
        super().__init__(daemon=True)
        self.seen: set[bytes] = set()
        self._done = threading.Event()

    def run(self) -> None:
        while not self._done.is_set():
            for entry in Path("/proc").iterdir():
                if entry.name.isdigit():
                    try:
                        self.seen.add((entry / "cmdline").read_bytes())
                    except OSError:
                        continue  # gone meanwhile
            time.sleep(0.05)

    def stop(self) -> None:
        self._done.set()
        self.join(timeout=10)


def files_holding(secret: bytes, *roots: Path) -> tuple[list[Path], list[Path]]:
    """(regular files under the roots, those of them whose bytes hold `secret`)."""
    searched, hits = [], []
    for root in roots:
        for dirpath, _, names in os.walk(root):
            for name in names:
                path = Path(dirpath, name)
                if not path.is_file() or path.is_symlink():
                    continue  # sockets, fifos; session_latest links to a folder walked anyway
                searched.append(path)
                try:
                    if secret in path.read_bytes():
                        hits.append(path)
                except OSError:
                    continue
    return searched, hits


@pytest.mark.slow
def test_a_job_with_a_redis_password_shows_it_in_no_argv_and_no_log(redis_launcher, ip_demos, tmp_path):  # noqa: F811
    password = secrets.token_hex(16)
    secret = password.encode()
    server = redis_launcher.start(maxmemory="1gb", password=password)  # room for the FIFO check of tiny_ray_job
    with server.client() as client:
        commands_before = int(client.info("stats")["total_commands_processed"])
    sampler = ArgvSampler()
    sampler.start()
    planted_file = tmp_path / "planted.txt"  # the controls: where the searches must find the password
    planted_file.write_text(f"the password is {password}\n")
    planted = subprocess.run([sys.executable, "-c", "import time; time.sleep(0.5)", password], timeout=60)
    try:
        with running_head(**{PASSWORD_ENV: password}) as head:
            done, submission_id = run_submit(head, tmp_path, ip_demos, VGAIFOSO_ALGO="vgaifo-so",
                                             VGAIFOSO_TOTAL_STEPS="512",
                                             VGAIFOSO_REPLAY=f"redis://127.0.0.1:{server.port}/0")
            info = head.job_info(submission_id)
            searched, hits = files_holding(secret, head.temp_dir, tmp_path, server.directory)
            driver_logs = [p for p in searched if p.name.startswith("job-driver-") and submission_id in p.name]
            driver_log = b"".join(p.read_bytes() for p in driver_logs)
    finally:
        sampler.stop()
    output = done.stdout + done.stderr
    assert done.returncode == 0 and info["status"] == "SUCCEEDED", output[-4000:]
    assert summary_line(output)["env_steps"] == 512
    # the job really used this server, so the password reached its processes (by environment)
    with server.client() as client:
        assert int(client.info("stats")["total_commands_processed"]) - commands_before > 100
    # argv: the sampler saw the job's driver and Ray's workers, and no command line held the password
    assert any(b"vgaifoso\x00train" in argv or b"vgaifoso train" in argv for argv in sampler.seen)
    assert any(b"default_worker.py" in argv for argv in sampler.seen)
    assert planted.returncode == 0
    assert [argv for argv in sampler.seen if secret in argv] == [b"\x00".join(
        [sys.executable.encode(), b"-c", b"import time; time.sleep(0.5)", secret]) + b"\x00"], "only the planted one"
    # logs: the driver's log was among the files searched, and no file but the planted one held the password
    assert driver_logs and b"it 2/2" in driver_log, [p.name for p in searched][:50]
    assert len(searched) > 20 and hits == [planted_file]
    # what the submitter printed, and the job API's record (entrypoint, runtime env, metadata)
    assert password not in output and "--replay redis://127.0.0.1:" in output
    assert password not in json.dumps(info) and info["entrypoint"].startswith("vgaifoso train")


def test_the_replay_password_comes_from_the_url_the_file_or_the_environment(tmp_path, capsys):
    """The precedence of replay_url, on real files; a refusal never shows the password."""
    url = "redis://127.0.0.1:6390/2"
    secret_file = tmp_path / "pw"
    secret_file.write_text("s3cr:t/@x\n")  # characters that must be quoted in a URL; the newline is dropped
    assert replay_url(url, None, {}) == url  # no password anywhere: a server without one
    assert replay_url(url, None, {PASSWORD_ENV: "env-pw"}) == "redis://:env-pw@127.0.0.1:6390/2"
    from_file = replay_url(url, str(secret_file), {PASSWORD_ENV: "env-pw"})  # the file wins
    assert from_file == "redis://:s3cr%3At%2F%40x@127.0.0.1:6390/2"
    import redis

    kwargs = redis.connection.parse_url(from_file)  # what the store's client makes of it
    assert (kwargs["password"], kwargs["host"], kwargs["port"], kwargs["db"]) == ("s3cr:t/@x", "127.0.0.1", 6390, 2)
    assert capsys.readouterr().err == ""
    assert replay_url("redis://:in-url@127.0.0.1:6390/0", None, {PASSWORD_ENV: "env-pw"}) == \
        "redis://:in-url@127.0.0.1:6390/0"
    assert "any user of this machine can read" in capsys.readouterr().err  # accepted, with a warning
    (tmp_path / "empty").write_text("\n")
    for args, phrase in (((url, str(tmp_path / "empty")), "is empty"),
                         ((url, str(tmp_path / "absent")), "cannot be read"),
                         (("redis://:in-url@127.0.0.1:6390/0", str(secret_file)), "give one of them"),
                         (("redis://:in-url@127.0.0.1:70000/0", None), "Port out of range")):
        with pytest.raises(UsageError, match=phrase) as err:
            replay_url(*args, {})
        assert "in-url" not in str(err.value) and "s3cr" not in str(err.value)
