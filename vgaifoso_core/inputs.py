"""What a user gives on the command line, checked before any work starts.

One owner for the rules every command shares: argparse types for numbers (a range, finite), checks
for the paths a command writes (`output_folder`, `output_file`) and for a Redis URL (`redis_url`),
and telling a pickle stream from a damaged file. A failure is a UsageError (or argparse's own error)
naming the flag; the `vgaifoso` entry point prints it as one line and exits 2. Config keys have
their ranges in config.py (`RANGES`); flags that set a config key take that key's range from there.
"""

from __future__ import annotations

import argparse
import math
import os
import socket
import sys
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any, NoReturn
from urllib.parse import SplitResult, urlsplit


class UsageError(ValueError):
    """Input that no command can use; the message names the flag and the fix."""


class OneLineParser(argparse.ArgumentParser):
    """argparse, but its errors are one `vgaifoso: error:` line (exit 2) like every other refusal,
    not a usage block that a log or a wrapper script would have to parse."""

    def error(self, message: str) -> NoReturn:
        print(f"vgaifoso: error: {message} (see `{self.prog} --help`)", file=sys.stderr)
        raise SystemExit(2)


# -- numbers -------------------------------------------------------------------------------------


def _bounds(lo: float, hi: float) -> str:
    return f"{lo:g} to {hi:g}" if isinstance(lo, float) or isinstance(hi, float) else f"{lo} to {hi}"


def integer(lo: int, hi: int) -> Callable[[str], int]:
    """An argparse type: an integer in [lo, hi]."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if not lo <= value <= hi:
            raise argparse.ArgumentTypeError(f"{value} is out of range: use {_bounds(lo, hi)}")
        return value

    parse.__name__ = "integer"
    return parse


def real(lo: float, hi: float) -> Callable[[str], float]:
    """An argparse type: a finite number in [lo, hi] (nan and inf refused)."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"{text} is not a finite number")
        if not lo <= value <= hi:
            raise argparse.ArgumentTypeError(f"{value:g} is out of range: use {_bounds(float(lo), float(hi))}")
        return value

    parse.__name__ = "number"
    return parse


def config_integer(key: str) -> Callable[[str], int]:
    """An argparse type for a flag that sets the config key `key`: the key's own range (config.RANGES)."""
    from .config import RANGES

    rng = RANGES[key]
    return integer(int(rng.lo), int(rng.hi))


def config_assignment(text: str) -> tuple[str, Any]:
    """An argparse type for `--set KEY=VALUE`: a dotted config key and its value, read as a TOML value
    (a number, true/false, a list, a quoted string) or, where that fails, as a bare string
    (`env.id=Hopper-v5`). The key and the value's type are checked by config.from_assignments."""
    key, sep, value = text.partition("=")
    key = key.strip()
    if not sep or not all(key.split(".")):
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE with a dotted config key, such as "
                                         f"ppo.init_log_std=-0.5; got {text!r}")
    try:
        return key, tomllib.loads(f"v = {value}")["v"]
    except tomllib.TOMLDecodeError:
        return key, value.strip()


def port_or_zero(text: str) -> int:
    """An argparse type: a TCP port to listen on, 0 for any free one."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a TCP port: use 1 to 65535, or 0 to pick a free one") from None
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"{value} is not a TCP port: use 1 to 65535, or 0 to pick a free one")
    return value


# -- paths ---------------------------------------------------------------------------------------


def _writable_parent(flag: str, path: Path) -> None:
    """The nearest existing folder above `path` is a folder this process may create entries in."""
    parent = path.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise UsageError(f"{flag} {path}: {parent} is a file, not a folder; choose a path under a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise UsageError(f"{flag} {path}: cannot create anything in {parent} (permission denied); "
                         "choose a folder this user may write")


def output_folder(flag: str, path: str | Path) -> Path:
    """A folder a command will write into: an existing folder, or one it may create."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise UsageError(f"{flag} {path} is a file, not a folder; choose a folder (it is made if missing)")
    if path.is_dir():
        if not os.access(path, os.W_OK | os.X_OK):
            raise UsageError(f"{flag} {path}: cannot write in this folder (permission denied)")
    else:
        _writable_parent(flag, path)
    return path


def output_file(flag: str, path: str | Path, suffix: str | None = None) -> Path:
    """A file a command will write: not a folder, with `suffix`, under a folder it may write."""
    path = Path(path)
    if path.is_dir():
        raise UsageError(f"{flag} {path} is a folder; give a file path" + (f" ending in {suffix}" if suffix else ""))
    if suffix is not None and path.suffix != suffix:
        raise UsageError(f"{flag} {path} must end in {suffix}")
    _writable_parent(flag, path)
    if path.parent.is_dir() and not os.access(path.parent, os.W_OK | os.X_OK):
        raise UsageError(f"{flag} {path}: cannot write in {path.parent} (permission denied)")
    return path


def is_pickle_stream(path: str | Path) -> bool:
    """Whether the file is what `pickle.dump` writes (protocol 2 to 5), not a zip (npz, torch.save) or
    garbage: the loaders refuse pickles, and say so rather than calling the file corrupt."""
    try:
        with open(path, "rb") as f:
            head = f.read(2)
    except OSError:
        return False
    return len(head) == 2 and head[0] == 0x80 and 2 <= head[1] <= 5


# -- URLs ----------------------------------------------------------------------------------------


REDIS_SCHEMES = ("redis", "rediss")
PASSWORD_ENV = "VGAIFOSO_REDIS_PASSWORD"
"""The Redis password of a `--replay` URL that carries none: environment, never argv (docs/deployment.md)."""


def redacted(url: str) -> str:
    """The URL with any password masked: what messages and logs may show."""
    try:
        parts = urlsplit(url)
    except ValueError:
        return "<unparsable URL>"
    if parts.password is None:
        return url
    netloc = parts.netloc.replace(f":{parts.password}@", ":***@", 1)
    return parts._replace(netloc=netloc).geturl()


def redis_url(flag: str, url: str) -> SplitResult:
    """A redis://[:password@]host:port/db URL whose every part is usable: scheme, host, a port of 1 to
    65535, a database index >= 0, nothing else. (Whether the server has that database is for the
    connection to find out.)"""
    shown = redacted(url)
    form = "redis://host:port/db (rediss:// for TLS)"
    try:
        parts = urlsplit(url)
        port = parts.port
    except ValueError as exc:
        raise UsageError(f"{flag} {shown}: {exc}; a Redis URL is {form}, with a port of 1 to 65535") from None
    if parts.scheme not in REDIS_SCHEMES:
        raise UsageError(f"{flag} {shown}: not a Redis URL; use {form}")
    if not parts.hostname:
        raise UsageError(f"{flag} {shown}: no host; use {form}")
    if port == 0:
        raise UsageError(f"{flag} {shown}: port 0 is not a port a server listens on; use 1 to 65535")
    db = parts.path.lstrip("/")
    if db and not (db.isascii() and db.isdigit()):
        raise UsageError(f"{flag} {shown}: database {db!r} is not an index (0, 1, ...); use {form}")
    if parts.query or parts.fragment:
        raise UsageError(f"{flag} {shown}: takes no ?query or #fragment; use {form}")
    return parts


def ray_address(flag: str, address: str | None) -> None:
    """A Ray cluster to join answers on its host:port before Ray is asked to join it: `ray.init`
    retries an address nothing listens on for minutes, printing a warning every few seconds.
    None, "auto" and "local" are Ray's own choices and are left to it."""
    if address in (None, "", "auto", "local"):
        return
    target = address.split("://", 1)[1] if "://" in address else address
    host, sep, port = target.split("/", 1)[0].rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not (port.isascii() and port.isdigit()) or not 1 <= int(port) <= 65535:
        raise UsageError(f"{flag} {address}: not a host:port address (e.g. 10.0.0.5:6379, or ray://host:10001)")
    try:
        socket.create_connection((host, int(port)), timeout=5).close()
    except OSError as exc:
        raise UsageError(f"{flag} {address}: nothing answers there ({exc.strerror or exc}); start the head with "
                         f"`ray start --head`, correct the address, or leave {flag} out for a local Ray") from None
