"""`open_store`: the backend a run's replay spec names. Apart from the interface (store.py), which
both backends implement, so that neither imports the other nor the interface imports them."""

from __future__ import annotations

from vgaifoso_core.inputs import redacted

from .embedded import EmbeddedStore
from .redis_store import RedisStore
from .store import ReplayStore


def open_store(spec: str | None, run_id: str, capacity: int, **options: object) -> ReplayStore:
    """The store a run's config names: None or "embedded" (in process), or a Redis URL
    "redis://[:password@]host:port/db" ("rediss://" for TLS); options go to RedisStore."""
    if spec is None or spec == "embedded":
        if options:
            raise ValueError(f"the embedded store takes no options, got {sorted(options)}")
        return EmbeddedStore(capacity, run_id)
    if isinstance(spec, str) and spec.startswith(("redis://", "rediss://")):
        return RedisStore(spec, run_id, capacity, **options)  # type: ignore[arg-type]
    shown = redacted(spec) if isinstance(spec, str) else repr(spec)
    raise ValueError(
        f"replay store spec {shown!r} not understood; use None or 'embedded' (in process), "
        "or 'redis://[:password@]host:port/db' ('rediss://' for TLS)"
    )
