"""The `train` command lines the service starts: one builder for the sweep's runs and the Ray job's
entrypoint, so both spell the command and its flags the same way."""

from __future__ import annotations

from collections.abc import Sequence


def train_command(program: Sequence[str], flags: Sequence[tuple[str, object | None]] = (),
                  switches: Sequence[str] = (), extra: Sequence[str] = ()) -> list[str]:
    """`PROGRAM train`, then the switches, then each flag whose value is set (None: left out), then `extra`."""
    argv = [*program, "train", *switches]
    for flag, value in flags:
        if value is not None:
            argv += [flag, str(value)]
    return argv + list(extra)
