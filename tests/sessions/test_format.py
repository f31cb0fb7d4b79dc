"""The session format on disk (dualarm_qp.sessions.format): values go through pack/unpack and a
call's arguments through freeze/thaw to the bit; a chunk the streaming writer writes reads back
whole and a changed byte is caught; the meta's checksum; the bounds of a record; atomic writes
leave nothing half-written."""

from __future__ import annotations

import io
import json

import numpy as np
import pinocchio as pin
import pytest

from dualarm_qp.errors import ConfigError
from dualarm_qp.sessions import format as fmt

ODD = np.array([5e-324, -0.0, 1 / 3, 1e-300, -2.5e-310, np.pi, np.nan, np.inf, -np.inf])


def _bits(x) -> np.ndarray:
    return np.asarray(x, dtype=np.float64).view(np.uint64)


def test_pack_unpack_keeps_arrays_poses_and_scalars_to_the_bit():
    pose = pin.SE3(pin.exp3(np.array([0.3, -1e-310, 2.0])), np.array([1 / 3, -0.0, 1e300]))
    value = {
        "odd": ODD,
        "big_endian": ODD.astype(">f8"),
        "matrix": np.arange(6, dtype=np.int16).reshape(2, 3),
        "scalar": np.float32(0.1),
        "zero_d": np.array(2.5),
        "pose": pose,
        "tuple": (1, "a", None),
        7: "an int key",
    }
    back = fmt.unpack(fmt.pack(value))
    assert np.array_equal(_bits(back["odd"]), _bits(ODD))
    assert back["big_endian"].dtype == np.dtype("<f8")
    assert np.array_equal(_bits(back["big_endian"]), _bits(ODD))
    assert back["matrix"].dtype == np.int16 and np.array_equal(back["matrix"], value["matrix"])
    assert back["scalar"] == np.float32(0.1) and back["zero_d"] == 2.5
    assert np.array_equal(_bits(back["pose"].homogeneous), _bits(pose.homogeneous))
    assert back["tuple"] == [1, "a", None] and back[7] == "an int key"
    # Arrays come back writable and not views of the packed bytes.
    back["odd"][0] = 1.0


def test_what_has_no_exact_encoding_is_its_repr_marked_unrecorded():
    class Opaque:
        def __repr__(self) -> str:
            return "<opaque>"

    assert fmt.unpack(fmt.pack({"x": Opaque()})) == {"x": fmt.Unrecorded("<opaque>")}
    assert fmt.unpack(fmt.pack(fmt.Unrecorded("kept"))) == fmt.Unrecorded("kept")


def test_freeze_thaw_round_trips_a_commands_arguments_to_the_bit():
    pose = pin.SE3(pin.exp3(np.array([0.1, 0.2, -0.3])), ODD[:3])
    args = (pose, ODD.copy(), None, 3, 2.5, True, "name", [1, [2.0, np.nan]], np.int64(7))
    frozen, kinds = fmt.freeze_args(args)
    assert kinds == "savvvvvxx"
    back = fmt.thaw_args(fmt.unpack(fmt.pack(frozen)), kinds)
    assert np.array_equal(_bits(back[0].homogeneous), _bits(pose.homogeneous))
    assert np.array_equal(_bits(back[1]), _bits(ODD))
    assert back[2:7] == [None, 3, 2.5, True, "name"]
    assert back[7][0] == 1 and np.isnan(back[7][1][1]) and back[8] == 7
    with pytest.raises(ValueError, match="unknown argument kind"):
        fmt.thaw_args([1], "?")


def test_an_argument_over_the_cap_or_unencodable_is_frozen_as_a_marker():
    """A string argument over the cap (``hold("x" * 10**7)`` is a hold the controller takes)
    was frozen as a plain value and written whole, 10 MB in one call past the per-record cap;
    it is a marker now, and so is an int beyond 64 bits (which msgpack's hook turned into its
    repr only later, in the writer thread)."""
    frozen, kinds = fmt.freeze_args((["x" * 1000] * 100, 1 << 70, "y" * 100_000, -(1 << 63)))
    assert kinds == "xxxv"
    big, huge, long = (fmt.unpack(f) for f in frozen[:3])
    assert isinstance(big, fmt.Unrecorded) and "cap" in big.repr
    assert huge == fmt.Unrecorded(repr(1 << 70))  # msgpack's hook gives it as its repr
    assert isinstance(long, fmt.Unrecorded) and "cap" in long.repr
    assert frozen[3] == -(1 << 63)
    fmt.pack(frozen)  # what goes into the chunk packs


def _chunk(n: int = 5, nq: int = 3, nv: int = 2) -> dict:
    rng = np.random.default_rng(0)
    ticks = {
        name: rng.standard_normal((n, *fmt.tick_shape(name, nq, nv)))
        for name in fmt.TICK_ARRAYS
        if name not in ("status", "kind")
    }
    ticks["status"] = np.zeros(n, np.uint8)
    ticks["kind"] = np.full(n, fmt.STOP, np.uint8)
    log = [[i, i, "event", "notice", {"text": f"entry {i}"}] for i in range(300)]
    return {"chunk": 0, "first_tick": 0, "n": n, "status_names": ["ok"], "ticks": ticks,
            "reasons": [[0, "why"]], "log": log}  # fmt: skip


def test_the_streamed_chunk_reads_back_whole_and_every_changed_byte_is_caught(tmp_path):
    chunk = _chunk()
    f = io.BytesIO()
    fmt.write_chunk(f, chunk, fmt.new_packer())
    data = f.getvalue()
    path = tmp_path / "chunk-000000.msgpack"
    back = fmt.unpack(fmt.chunk_body(path, data))
    for name in fmt.TICK_ARRAYS:
        assert np.array_equal(_bits(back["ticks"][name]), _bits(chunk["ticks"][name])), name
    assert back["log"] == chunk["log"] and back["reasons"] == chunk["reasons"]
    # One piece or streamed: the same map under the same kind of trailer.
    assert fmt.unpack(fmt.chunk_body(path, fmt.frame_chunk(fmt.pack(chunk))))["n"] == chunk["n"]
    for i in range(0, len(data), max(1, len(data) // 97)):
        bad = bytearray(data)
        bad[i] ^= 0x10
        with pytest.raises(ConfigError, match=r"chunk-000000\.msgpack: corrupt chunk"):
            fmt.chunk_body(path, bytes(bad))
    with pytest.raises(ConfigError, match="no checksum trailer"):
        fmt.chunk_body(path, data[: fmt.TRAILER_SIZE - 1])
    with pytest.raises(ConfigError, match="the trailer says"):
        fmt.chunk_body(path, b"x" + data)


def test_the_meta_checksum_is_of_its_canonical_json_without_the_checksum():
    meta = {"dt": 0.001, "q0": np.array([0.5, -0.0]), "preset": "p", "nested": {"b": 1, "a": 2}}
    c = fmt.meta_checksum(meta)
    same = json.loads(json.dumps(meta, default=fmt.jsonable))
    same = dict(reversed(list(same.items())), checksum=12345)
    assert fmt.meta_checksum(same) == c
    assert fmt.meta_checksum({**meta, "dt": 0.002}) != c
    with pytest.raises(TypeError, match="not JSON serialisable: object"):
        fmt.jsonable(object())


def test_bounded_pack_keeps_what_fits_and_marks_the_rest():
    small = {"a": 1, "b": [1.0, 2.0]}
    data, why = fmt.bounded_pack(small, 1 << 16)
    assert why is None and fmt.unpack(data) == small
    data, why = fmt.bounded_pack({"keep": 1, "pad": "x" * 100_000}, 1 << 16)
    assert why.startswith("100") and "cap" in why
    assert fmt.unpack(data) == {"keep": 1, "pad": fmt.Unrecorded("<cut: 100005 bytes>")}
    deep: list = []
    for _ in range(1100):  # deeper than msgpack packs (1024)
        deep = [deep]
    data, why = fmt.bounded_pack({"deep": deep, "ok": "y", ("a", "tuple"): 2}, 1 << 16)
    assert why.startswith("unencodable")
    back = fmt.unpack(data)
    assert back["ok"] == "y" and back["deep"].repr.startswith("<cut: unencodable")
    assert back["('a', 'tuple')"] == 2  # an odd key as its repr
    many = {f"k{i}": i for i in range(200)}
    many["pad"] = "x" * 100_000
    back = fmt.unpack(fmt.bounded_pack(many, 1 << 16)[0])
    assert len(back) == 65 and back["..."] == fmt.Unrecorded("<cut: 137 more fields>")


def test_write_atomic_replaces_whole_or_leaves_the_old_file(tmp_path):
    path = tmp_path / "session.json"
    assert fmt.write_atomic(path, b"first", fsync=True) == 5
    assert path.read_bytes() == b"first"

    def fails(f) -> None:
        f.write(b"half")
        raise OSError(28, "No space left on device")

    with pytest.raises(OSError, match="No space left"):
        fmt.write_atomic(path, fails, fsync=False)
    assert path.read_bytes() == b"first"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["session.json"]  # no .tmp left
