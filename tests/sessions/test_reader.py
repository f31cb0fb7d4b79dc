"""The session reader (dualarm_qp.sessions.reader): a malformed or damaged session fails
naming the file and the key; what a crash leaves loads, and says what it lacks."""

from __future__ import annotations

import json
import shutil

import msgpack
import pytest

from dualarm_qp.errors import ConfigError
from dualarm_qp.sessions.format import frame_chunk, meta_checksum
from dualarm_qp.sessions.reader import load_session

import session_script


@pytest.fixture(scope="module")
def omni(tmp_path_factory):
    d = tmp_path_factory.mktemp("omni") / "session"
    out = session_script.record(d, sim_clock=True, chunk_seconds=0.5)
    return d, out


# -- malformed sessions ---------------------------------------------------------------------------
@pytest.fixture
def copy(omni, tmp_path):
    d = tmp_path / "copy"
    shutil.copytree(omni[0], d)
    return d


def test_missing_paths_name_themselves(tmp_path):
    with pytest.raises(ConfigError, match="nowhere: no such session directory"):
        load_session(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ConfigError, match=r"empty/session\.json: missing"):
        load_session(tmp_path / "empty")
    (tmp_path / "file").write_text("x")
    with pytest.raises(ConfigError, match="not a session directory"):
        load_session(tmp_path / "file")


def test_a_bad_session_json_names_the_file_and_key(copy):
    meta = copy / "session.json"
    good = meta.read_text()
    meta.write_text(good[:-20])
    with pytest.raises(ConfigError, match=r"session\.json: not valid JSON"):
        load_session(copy)
    meta.write_text(good.replace('"dt": 0.01', '"dt": -1'))
    with pytest.raises(ConfigError, match=r"session\.json: key 'dt': expected a positive number"):
        load_session(copy)
    meta.write_text(good.replace('"version": 2', '"version": 99'))
    with pytest.raises(ConfigError, match="key 'version'"):
        load_session(copy)
    meta.write_text(good.replace('"format": "dualarm-qp session"', '"format": "other"'))
    with pytest.raises(ConfigError, match="key 'format'"):
        load_session(copy)


def test_a_corrupt_middle_chunk_names_the_file(copy):
    (copy / "chunk-000002.msgpack").write_bytes(b"\xc1\xc1 not msgpack")
    with pytest.raises(ConfigError, match=r"chunk-000002\.msgpack: corrupt chunk"):
        load_session(copy)


def test_a_missing_middle_chunk_names_the_file(copy):
    (copy / "chunk-000003.msgpack").unlink()
    with pytest.raises(ConfigError, match=r"chunk-000003\.msgpack: missing, but later chunks"):
        load_session(copy)


def test_a_chunk_of_another_shape_names_the_key(copy):
    f = copy / "chunk-000001.msgpack"
    chunk = msgpack.unpackb(f.read_bytes()[:-16], raw=False, strict_map_key=False)  # no trailer
    chunk["ticks"]["q"] = chunk["ticks"]["v"][:10]  # the wrong bytes under q
    f.write_bytes(frame_chunk(msgpack.packb(chunk, use_bin_type=True)))  # a valid CRC32
    with pytest.raises(ConfigError, match=r"chunk-000001\.msgpack: key 'ticks\.q': expected"):
        load_session(copy)


def test_a_truncated_last_chunk_is_an_error_unless_skipped_or_a_crash(copy):
    """A closed session's chunks were all renamed whole: a truncated last one is damage, named;
    ``skip_corrupt`` loads what is before it; in a crashed (not closed) session it is the
    tail a crash may leave, skipped and said."""
    f = copy / "chunk-000005.msgpack"
    f.write_bytes(f.read_bytes()[:1000])
    (copy / ".chunk-000006.msgpack.tmp").write_bytes(b"half")
    with pytest.raises(ConfigError, match=r"chunk-000005\.msgpack: corrupt chunk"):
        load_session(copy)
    s = load_session(copy, skip_corrupt=True)
    assert s.ticks == 250 and s.chunks == 5
    text = " ".join(s.notes)
    assert "chunk-000005.msgpack is corrupt, skipped with the 0 chunks after it" in text
    assert ".chunk-000006.msgpack.tmp" in text
    assert "closed with 300 ticks in 6 chunks, but 250 ticks in 5 chunks are readable" in text

    meta = json.loads((copy / "session.json").read_text())
    meta["closed"] = False
    meta["checksum"] = meta_checksum(meta)
    (copy / "session.json").write_text(json.dumps(meta))
    s = load_session(copy)
    assert s.ticks == 250 and "last chunk chunk-000005.msgpack unreadable" in " ".join(s.notes)
