"""One environment step as the rollout workers write it, and its msgpack wire format.

Records cross process and machine boundaries (Ray workers -> Redis -> learners), so the format is
explicit and self-checking: msgpack only (unpickling untrusted bytes can run code), numpy arrays
as raw little-endian bytes with their dtype and shape, and a schema version so that a reader never
misreads records written by another version. Anything a reader cannot fully validate is refused
with `RecordError`, never half-decoded.
"""

from __future__ import annotations

import operator
from dataclasses import dataclass, fields
from typing import Any

import msgpack
import numpy as np

SCHEMA_VERSION = 1
"""Bump on any change to the fields or their meaning; readers refuse other versions."""

DEFAULT_MAX_RECORD_BYTES = 8 * 1024 * 1024
"""Largest encoded record accepted (a 64x64x3 frame + state is about 12.5 kB; 1024x1024x3 about 3 MB)."""

MAX_ID_LENGTH = 256
"""Longest run id or episode id (ids are part of store keys)."""

_ARRAY_DTYPES = {"state": np.dtype("<f8"), "frame": np.dtype("|u1"), "action": np.dtype("<f4")}
"""The one dtype each array field may have on the wire (the dtype whitelist)."""

_ARRAY_NDIM = {"state": 1, "frame": 3, "action": 1}
_WIRE_DTYPE = {name: (dtype.str, dtype.itemsize) for name, dtype in _ARRAY_DTYPES.items()}


class RecordError(ValueError):
    """Bytes that are not a valid record of this schema (garbage, truncated, oversized, other schema)."""


@dataclass(frozen=True, eq=False, repr=False)
class StepRecord:
    """What one env step leaves in the replay store; the frame at step t of an episode with its state.

    The action fields belong to the step that led *to* this state: `action` was taken in the state
    of record t-1 under `policy_version`, with `log_prob` of it and `value` of that earlier state.
    The reset record (t=0) has no action. Arrays are copied on construction unless already
    read-only, so a worker may reuse its render buffer; they are read-only afterwards.

    Fields: state float64 [state_dim]; frame uint8 [H, W, 3]; action float32 [action_dim] or None.
    """

    run_id: str
    worker_id: int
    seq: int
    """Per-worker sequence number, strictly increasing across all of the worker's records."""
    episode_id: str
    """Unique across workers, e.g. f"{worker_id}-{n}"."""
    t: int
    """Step index in the episode; the reset frame is t=0."""
    state: np.ndarray
    frame: np.ndarray
    action: np.ndarray | None
    log_prob: float | None
    value: float | None
    terminated: bool
    truncated: bool
    policy_version: int

    def __post_init__(self) -> None:
        for name in ("run_id", "episode_id"):
            if not isinstance(getattr(self, name), str):
                raise ValueError(f"{name} must be a str, got {type(getattr(self, name)).__name__}")
        for name in ("worker_id", "seq", "t", "policy_version"):
            object.__setattr__(self, name, _as_int(name, getattr(self, name)))
        for name in ("terminated", "truncated"):
            flag = getattr(self, name)
            if not isinstance(flag, (bool, np.bool_)):
                raise ValueError(f"{name} must be a bool, got {type(flag).__name__}")
            object.__setattr__(self, name, bool(flag))
        for name in ("log_prob", "value"):
            number = getattr(self, name)
            if number is not None:
                if isinstance(number, (bool, np.bool_)) or not isinstance(number, (int, float, np.floating, np.integer)):
                    raise ValueError(f"{name} must be a float or None, got {type(number).__name__}")
                object.__setattr__(self, name, float(number))
        frame = self.frame
        if not isinstance(frame, np.ndarray) or frame.dtype != np.uint8:
            # No silent cast: a float frame in [0, 1] would become all zeros.
            raise ValueError(f"frame must be a uint8 array, got {getattr(frame, 'dtype', type(frame).__name__)}")
        object.__setattr__(self, "frame", _frozen(frame, np.uint8))
        object.__setattr__(self, "state", _frozen(np.asarray(self.state), np.float64))
        if self.action is not None:
            object.__setattr__(self, "action", _frozen(np.asarray(self.action), np.float32))
        if problem := _record_problem(self.__dict__):
            raise ValueError(problem)

    def __repr__(self) -> str:
        action = None if self.action is None else self.action.shape
        return (
            f"StepRecord(run_id={self.run_id!r}, worker_id={self.worker_id}, seq={self.seq}, "
            f"episode_id={self.episode_id!r}, t={self.t}, state={self.state.shape}, frame={self.frame.shape}, "
            f"action={action}, policy_version={self.policy_version})"
        )

    @property
    def key(self) -> tuple[str, int]:
        """(episode_id, t): how stores address a record."""
        return (self.episode_id, self.t)


def _as_int(name: str, value: Any) -> int:
    if isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name} must be an int, got bool")
    try:
        return operator.index(value)
    except TypeError:
        raise ValueError(f"{name} must be an int, got {type(value).__name__}") from None


def _record_problem(values: dict[str, Any]) -> str | None:
    """What is wrong with a record's fields once their types are right, or None. One set of rules for
    records built in memory and records decoded from the wire."""
    for name in ("run_id", "episode_id"):
        if not 0 < len(values[name]) <= MAX_ID_LENGTH:
            return f"{name} must be a non-empty str of at most {MAX_ID_LENGTH} chars, got {values[name]!r}"
    for name in ("worker_id", "seq", "t", "policy_version"):
        if values[name] < 0:
            return f"{name} must be >= 0, got {values[name]}"
    frame, state, action = values["frame"], values["state"], values["action"]
    if frame.ndim != 3 or frame.shape[2] != 3 or frame.shape[0] == 0 or frame.shape[1] == 0:
        return f"frame must have shape [H, W, 3], got {frame.shape}"
    if state.ndim != 1 or state.size == 0:
        return f"state must have shape [state_dim], got {state.shape}"
    if (action is None) != (values["t"] == 0):
        return f"action must be None exactly at t=0 (the reset frame); t={values['t']}"
    if action is not None and action.ndim != 1:
        return f"action must have shape [action_dim], got {action.shape}"
    return None


def _frozen(array: np.ndarray, dtype: type) -> np.ndarray:
    """A read-only array of `dtype`: copied unless it already is one (decoded arrays are not copied)."""
    if array.dtype == dtype and not array.flags.writeable:
        return array
    out = np.array(array, dtype=dtype, copy=True)
    out.flags.writeable = False
    return out


_FIELDS = tuple(f.name for f in fields(StepRecord))
_WIRE_KEYS = frozenset(("schema", *_FIELDS))


def _pack_array(name: str, array: np.ndarray) -> list[Any]:
    dtype = _ARRAY_DTYPES[name]
    data = array if array.dtype == dtype and array.flags.c_contiguous else np.ascontiguousarray(array, dtype=dtype)
    return [dtype.str, list(data.shape), memoryview(data).cast("B")]  # msgpack packs it as bin, uncopied


def encode_record(rec: StepRecord, max_bytes: int = DEFAULT_MAX_RECORD_BYTES) -> bytes:
    """msgpack bytes of a record; ValueError if it would exceed `max_bytes` (readers would refuse it)."""
    table: dict[str, Any] = {"schema": SCHEMA_VERSION, **rec.__dict__}  # __dict__: exactly the fields
    for name in _ARRAY_DTYPES:
        if table[name] is not None:
            table[name] = _pack_array(name, table[name])
    data = msgpack.packb(table, use_bin_type=True)
    if len(data) > max_bytes:
        raise ValueError(f"encoded record is {len(data)} bytes, over the limit of {max_bytes}")
    return data


def decode_record(data: bytes, max_bytes: int = DEFAULT_MAX_RECORD_BYTES) -> StepRecord:
    """The record in `data`, fully validated; RecordError for anything else."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise RecordError(f"record must be bytes, got {type(data).__name__}")
    if len(data) > max_bytes:
        raise RecordError(f"record is {len(data)} bytes, over the limit of {max_bytes}")
    try:
        # The max_*_len bounds stop a few hostile header bytes from asking for huge allocations.
        table = msgpack.unpackb(
            data, raw=False, use_list=True, strict_map_key=True,
            max_bin_len=max_bytes, max_str_len=4 * MAX_ID_LENGTH, max_array_len=8,
            max_map_len=len(_WIRE_KEYS), max_ext_len=0,
        )
    except Exception as err:  # msgpack raises ValueError, FormatError, StackError, ... on bad input
        raise RecordError(f"not a msgpack record ({type(err).__name__}: {err}); truncated or garbage bytes?") from None
    if not isinstance(table, dict):
        raise RecordError(f"record must be a msgpack map, got {type(table).__name__}")
    schema = table.get("schema")
    if schema != SCHEMA_VERSION or isinstance(schema, bool):
        raise RecordError(f"record schema {schema!r}, this reader knows only schema {SCHEMA_VERSION}")
    if table.keys() != _WIRE_KEYS:
        missing = sorted(_WIRE_KEYS - table.keys())
        extra = sorted(map(str, table.keys() - _WIRE_KEYS))
        raise RecordError(f"record fields wrong: missing {missing}, unknown {extra}")
    del table["schema"]  # what is left is exactly the record's fields
    for name, types in _WIRE_TYPES:
        if type(table[name]) not in types:
            raise RecordError(f"field {name} has wire type {type(table[name]).__name__}")
    for name in _ARRAY_DTYPES:
        if table[name] is not None:
            table[name] = _unpack_array(name, table[name])
    if problem := _record_problem(table):
        raise RecordError(f"invalid record: {problem}")
    # The wire types are exact and the arrays read-only views of the right dtype, which is everything
    # __post_init__ would convert: build the record without converting again (decoding is the hot path).
    rec = StepRecord.__new__(StepRecord)
    rec.__dict__.update(table)
    return rec


_WIRE_TYPES = (
    ("run_id", (str,)), ("episode_id", (str,)), ("worker_id", (int,)), ("seq", (int,)), ("t", (int,)),
    ("policy_version", (int,)), ("terminated", (bool,)), ("truncated", (bool,)),
    ("log_prob", (float, type(None))), ("value", (float, type(None))),
    ("state", (list,)), ("frame", (list,)), ("action", (list, type(None))),
)
"""Each field's exact wire types, so that e.g. a bool never passes for an int nor an int for a float."""


def _bad_shape(name: str, shape: Any) -> RecordError:
    return RecordError(f"array {name} has bad shape {shape!r} (want {_ARRAY_NDIM[name]} non-negative ints)")


def _unpack_array(name: str, packed: list[Any]) -> np.ndarray:
    if len(packed) != 3:
        raise RecordError(f"array {name} must be [dtype, shape, bytes]")
    dtype_str, shape, raw = packed
    want_dtype, itemsize = _WIRE_DTYPE[name]
    if dtype_str != want_dtype:
        raise RecordError(f"array {name} has dtype {dtype_str!r}, only {want_dtype!r} is accepted")
    if type(shape) is not list or len(shape) != _ARRAY_NDIM[name]:
        raise _bad_shape(name, shape)
    count = itemsize
    for n in shape:
        if type(n) is not int or n < 0:
            raise _bad_shape(name, shape)
        count *= n
    if type(raw) is not bytes:
        raise RecordError(f"array {name} data must be msgpack bin, got {type(raw).__name__}")
    if count != len(raw):
        raise RecordError(f"array {name}: shape {shape} needs {count} bytes, got {len(raw)}")
    return np.ndarray(shape, _ARRAY_DTYPES[name], raw)  # a read-only view of the immutable bytes
