"""Replay store of the imitator's step records: one interface, an in-process and a Redis backend.

    store = open_store(None, run_id, capacity)              # in process
    store = open_store("redis://:pw@host:6380/0", run_id, capacity)
    store.put(records); batch = store.sample_stacks(256, 3, rng)
"""

from .embedded import EmbeddedStore
from .factory import open_store
from .records import SCHEMA_VERSION, RecordError, StepRecord, decode_record, encode_record
from .redis_store import RedisStore
from .store import (
    Key, ReplayStore, StackBatch, StoreAuthError, StoreError, StoreFullError, StoreUnavailableError,
)

__all__ = [
    "SCHEMA_VERSION", "EmbeddedStore", "Key", "RecordError", "RedisStore", "ReplayStore", "StackBatch",
    "StepRecord", "StoreAuthError", "StoreError", "StoreFullError", "StoreUnavailableError",
    "decode_record", "encode_record", "open_store",
]
