"""The record codec: msgpack only, and every kind of bad input refused with RecordError."""

from __future__ import annotations

import ast
import pickle
from pathlib import Path

import msgpack
import numpy as np
import pytest
from replay_helpers import step_record

import services.replay
from services.replay import SCHEMA_VERSION, RecordError, StepRecord, decode_record, encode_record


def wire(rec: StepRecord) -> dict:
    return msgpack.unpackb(encode_record(rec))


def test_round_trip_keeps_every_field_and_dtype():
    for rec in (step_record("r", 3, 41, 7, 0, size=64), step_record("r", 3, 42, 7, 1, terminated=True)):
        back = decode_record(encode_record(rec))
        for name in ("run_id", "worker_id", "seq", "episode_id", "t", "log_prob", "value",
                     "terminated", "truncated", "policy_version"):
            assert getattr(back, name) == getattr(rec, name)
        np.testing.assert_array_equal(back.frame, rec.frame)
        np.testing.assert_array_equal(back.state, rec.state)
        assert back.frame.dtype == np.uint8 and back.state.dtype == np.float64
        assert (back.action is None) == (rec.t == 0)
        if back.action is not None:
            assert back.action.dtype == np.float32
            np.testing.assert_array_equal(back.action, rec.action)
        assert not back.frame.flags.writeable


def test_wire_format_is_plain_msgpack_with_raw_arrays():
    table = wire(step_record("r", 0, 1, 0, 1))
    assert table["schema"] == SCHEMA_VERSION == 1
    assert table["frame"] == ["|u1", [8, 8, 3], bytes(table["frame"][2])]
    assert table["state"][:2] == ["<f8", [4]] and table["action"][:2] == ["<f4", [2]]
    assert len(encode_record(step_record("r", 0, 1, 0, 1, size=64))) < 12_700  # about 12.4 kB


def test_truncated_records_are_refused():
    data = encode_record(step_record("r", 0, 1, 0, 1))
    for cut in list(range(0, 64)) + list(range(64, len(data), 37)) + [len(data) - 1]:
        with pytest.raises(RecordError):
            decode_record(data[:cut])


def test_garbage_is_refused():
    rng = np.random.default_rng(0)
    samples = [rng.bytes(int(n)) for n in rng.integers(1, 400, size=300)]
    samples += [b"", b"\x00", b"\xc1", msgpack.packb(1), msgpack.packb([1, 2]), msgpack.packb("text"),
                pickle.dumps({"schema": 1}), encode_record(step_record("r", 0, 1, 0, 1)) + b"\x00"]
    for data in samples:
        with pytest.raises(RecordError):
            decode_record(data)
    with pytest.raises(RecordError):
        decode_record("not bytes")  # type: ignore[arg-type]


def test_oversized_input_is_refused_before_allocating():
    data = encode_record(step_record("r", 0, 1, 0, 1))
    with pytest.raises(RecordError, match="limit"):
        decode_record(data, max_bytes=len(data) - 1)
    huge_bin_header = msgpack.packb({"schema": 1})[:-1] + b"\xc6\xff\xff\xff\xf0"  # claims a 4 GB bin
    with pytest.raises(RecordError):
        decode_record(huge_bin_header)
    with pytest.raises(ValueError, match="limit"):
        encode_record(step_record("r", 0, 1, 0, 1, size=64), max_bytes=1000)


@pytest.mark.parametrize("schema", [2, 0, "1", None, True])
def test_other_schemas_are_refused(schema):
    table = wire(step_record("r", 0, 1, 0, 1))
    table["schema"] = schema
    with pytest.raises(RecordError, match="schema"):
        decode_record(msgpack.packb(table))
    del table["schema"]
    with pytest.raises(RecordError, match="schema"):
        decode_record(msgpack.packb(table))


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda t: t["frame"].__setitem__(0, "<f4"), "dtype"),
        (lambda t: t["frame"].__setitem__(0, "|O"), "dtype"),
        (lambda t: t["state"].__setitem__(0, ">f8"), "dtype"),
        (lambda t: t["frame"].__setitem__(1, [8, 8, 4]), "bytes"),
        (lambda t: t["frame"].__setitem__(1, [192]), "shape"),
        (lambda t: t["frame"].__setitem__(1, [8, -8, -3]), "shape"),
        (lambda t: t.__setitem__("frame", ["|u1", [8, 0, 3], b""]), "H, W, 3"),
        (lambda t: t.__setitem__("frame", ["|u1", [8, 8, 1], bytes(64)]), "H, W, 3"),
        (lambda t: t.__setitem__("state", ["<f8", [0], b""]), "state_dim"),
        (lambda t: t.__setitem__("action", ["<f4", [1, 2], bytes(8)]), "shape"),
        (lambda t: t.__setitem__("run_id", ""), "run_id"),
        (lambda t: t.__setitem__("episode_id", "e" * 257), "episode_id"),
        (lambda t: t.__setitem__("t", 0), "t=0"),
        (lambda t: t.__setitem__("worker_id", -2), "worker_id"),
        (lambda t: t["frame"].__setitem__(2, "text"), "bin"),
        (lambda t: t.__setitem__("extra", 1), "max_map_len"),
        (lambda t: t.update({"extra": t.pop("value")}), "unknown"),
        (lambda t: t.pop("policy_version"), "missing"),
        (lambda t: t.__setitem__("seq", True), "seq"),
        (lambda t: t.__setitem__("seq", -1), "seq"),
        (lambda t: t.__setitem__("terminated", 1), "terminated"),
        (lambda t: t.__setitem__("log_prob", 1), "log_prob"),
        (lambda t: t.__setitem__("action", None), "action"),
        (lambda t: t.__setitem__("frame", [1, 2]), "frame"),
    ],
)
def test_fields_are_validated(change, message):
    table = wire(step_record("r", 0, 1, 0, 1))
    change(table)
    with pytest.raises(RecordError, match=message):
        decode_record(msgpack.packb(table))


def test_record_construction_validates_and_copies():
    frame = np.zeros((4, 4, 3), dtype=np.uint8)
    rec = step_record("r", 0, 0, 0, 0, frame=frame)
    frame[:] = 255  # a worker reusing its render buffer
    assert rec.frame.max() == 0 and not rec.frame.flags.writeable
    with pytest.raises(ValueError, match="uint8"):
        step_record("r", 0, 0, 0, 0, frame=np.zeros((4, 4, 3), dtype=np.float32))
    with pytest.raises(ValueError, match="H, W, 3"):
        step_record("r", 0, 0, 0, 0, frame=np.zeros((4, 4), dtype=np.uint8))
    with pytest.raises(ValueError, match="t=0"):
        step_record("r", 0, 0, 0, 0, action=np.zeros(2))
    with pytest.raises(ValueError, match="t=0"):
        step_record("r", 0, 1, 0, 1, action=None)
    with pytest.raises(ValueError, match="seq"):
        step_record("r", 0, -1, 0, 0)
    with pytest.raises(ValueError, match="run_id"):
        step_record("", 0, 0, 0, 0)
    assert "frame=(8, 8, 3)" in repr(step_record("r", 0, 0, 0, 0))  # no pixel dump in logs


def test_replay_package_never_uses_pickle():
    root = Path(services.replay.__file__).parent
    banned = {"pickle", "cPickle", "_pickle", "dill", "cloudpickle", "shelve", "marshal"}
    files = sorted(root.rglob("*.py"))
    assert len(files) >= 4
    for path in files:
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names = {alias.name.split(".")[0] for alias in node.names}
            elif isinstance(node, ast.ImportFrom):
                names = {(node.module or "").split(".")[0]}
            elif isinstance(node, ast.Call) and getattr(node.func, "id", None) == "__import__":
                names = {getattr(node.args[0], "value", "")} if node.args else set()
            else:
                continue
            assert not names & banned, f"{path.name} imports {names & banned}"
