"""The probing / typed JSON paths (``iter_json_records``) give what the exact whole-chunk parse gives.

The nuScenes reader probes sample_data / ego_pose chunks with msgspec and decodes only the fields it
reads; a chunk that does not fit goes the exact path.  These tests build nasty tables and compare
the reader's written bytes with a run where every chunk is forced onto the exact path.
"""
from __future__ import annotations

import gc
import hashlib
import json
import math

import msgspec
import pytest

import pvi.formats.common as common
from pvi.formats import write_tables
from pvi.formats.common import RecordFilter, gc_paused, iter_json_records
from test_formats_nuscenes import reader, scene_tables, write_scene


def _no_fast_path(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every chunk takes the exact path (the code before the probing / typed paths)."""
    def refuse(*args, **kwargs):
        raise msgspec.ValidationError("forced exact path")
    monkeypatch.setattr(common.RecordFilter, "probe", refuse)
    monkeypatch.setattr(common, "_typed_columns", refuse)


def _hashes(tables, out) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in write_tables(tables, out)}


def _counting(monkeypatch: pytest.MonkeyPatch) -> dict[str, int]:
    """Counts of fast decodes that succeeded (to check the fast path really ran)."""
    n = {"probe": 0, "typed": 0}
    probe, typed = common.RecordFilter.probe, common._typed_columns

    def counted_probe(self, data):
        out = probe(self, data)
        n["probe"] += 1
        return out

    def counted_typed(data, shape):
        out = typed(data, shape)
        n["typed"] += 1
        return out
    monkeypatch.setattr(common.RecordFilter, "probe", counted_probe)
    monkeypatch.setattr(common, "_typed_columns", counted_typed)
    return n


def nasty_scene() -> dict[str, list[dict]]:
    """The hand-built scene plus: a sample without LIDAR_TOP key frame (missing ego pose), two
    samples at one timestamp, an instance of an unknown category, sweeps whose poses are absent or
    hold NaN, integer and -0 coordinates, a boolean and a short translation, a repeated key."""
    t = scene_tables()
    t["sample_data"] = [r for r in t["sample_data"] if r["token"] != "sd_LIDAR_TOP_2"]  # no ego pose
    s3 = dict(t["sample"][3], token="s3b")  # same timestamp as s3
    t["sample"].append(s3)
    t["instance"].append({"token": "i_odd", "category_token": "c_nope", "nbr_annotations": 1,
                          "first_annotation_token": "a_odd", "last_annotation_token": "a_odd"})
    t["sample_annotation"].append(dict(t["sample_annotation"][0], token="a_odd", instance_token="i_odd"))
    t["sample_annotation"][1]["translation"] = [110, -0, 1]  # integers, -0
    t["sample_annotation"][2]["translation"] = [True, 205.0, 0.9]  # malformed: dropped
    t["sample_annotation"][3]["size"] = [0.5, 1.0]  # short: NaN size, kept
    t["sample_annotation"][4]["rotation"] = [1, 0, 0, 0]
    t["ego_pose"][1]["translation"] = [99, 200, 0]
    for k, r in enumerate(t["ego_pose"]):
        if r["token"].startswith("ep_sweep"):
            r["translation"] = [math.nan, 0.0, 0.0] if k % 2 else [0.0, 0.0, 0.0]
    t["sample_data"].append(dict(t["sample_data"][1], token="sweep_x", is_key_frame=False,
                                 ego_pose_token="ep_absent"))
    return t


@pytest.mark.parametrize("chunk_mb", [None, 300 / (1 << 20)])
def test_fast_paths_write_the_exact_paths_bytes(tmp_path, monkeypatch, chunk_mb):
    root = write_scene(tmp_path / "raw", nasty_scene(), allow_nan=True)
    over = {} if chunk_mb is None else {"json_chunk_mb": chunk_mb}
    n = _counting(monkeypatch)
    fast = reader(**over).read(root)
    monkeypatch.undo()
    assert n["probe"] > 0 and n["typed"] > 0  # the fast paths ran (on the chunks without NaN)
    _no_fast_path(monkeypatch)
    exact = reader(**over).read(root)
    assert _hashes(fast, tmp_path / "fast") == _hashes(exact, tmp_path / "exact")
    reasons = "\n".join(fast.quarantine["reason"])
    for kind in ("missing ego pose", "duplicate timestamp", "unknown class", "non-finite position",
                 "non-finite size"):
        assert kind in reasons, kind


def _write(path, text: str) -> None:
    path.write_text(text)


def _exact(path, chunk, flt):
    """What the exact path selects: parse each chunk whole, select on the field's values."""
    out, off = [], 0
    for recs in common.iter_json_array(path, chunk, progress=False):
        keep = flt.select(common.column(recs, flt.field, path, off), path, off)
        out += [r for r, k in zip(recs, keep) if k]
        off += len(recs)
    return out


FLAG = RecordFilter("k", bool, lambda v, p, o: v)


@pytest.mark.parametrize("chunk", [1, 64, 1 << 20])
@pytest.mark.parametrize("body", [
    # a plain table: sweeps skipped
    '[{"k": true, "v": [1, 2]}, {"k": false, "v": [3]}, {"k": true, "v": [4.5, -0]}]',
    # NaN in a skipped record: the standard library parses the chunk
    '[{"k": true, "v": [1]}, {"k": false, "v": [NaN]}]',
    # 1e400 in a skipped record (msgspec accepts it, orjson does not) and a long int in a kept one:
    # the standard library keeps it exact, as on the exact path
    '[{"k": true, "v": [123456789012345678901234567890]}, {"k": false, "v": [1e400]}, {"k": false}]',
    # a repeated key: the last one counts
    '[{"k": false, "k": true, "v": [1]}, {"k": true, "k": false, "v": [2]}]',
    # a string holding the record boundary
    '[{"k": true, "s": "a }, { b"}, {"k": false, "s": "}, {"}, {"k": true, "s": "x"}]',
])
def test_probe_selects_what_the_exact_path_selects(tmp_path, chunk, body):
    p = tmp_path / "t.json"
    _write(p, body)
    got = [r for c in iter_json_records(p, chunk, FLAG, progress=False) for r in c.records]
    want = _exact(p, chunk, FLAG)
    assert got == want
    types = lambda recs: [type(x) for r in recs for x in r.get("v", [])]  # noqa: E731
    assert types(got) == types(want)  # an int stays an int (1 == 1.0 would hide it)
    assert sum(c.n for c in iter_json_records(p, chunk, FLAG, progress=False)) == len(json.loads(body))


def test_long_int_in_a_kept_record_stays_exact(tmp_path):
    p = tmp_path / "t.json"
    # one chunk holds the first two records (the last one always ends the file's last chunk)
    _write(p, '[{"k": true, "v": [123456789012345678901234567890]}, {"k": false, "v": [1e400]}, {"k": false}]')
    (rec,) = [r for c in iter_json_records(p, 1 << 20, FLAG, progress=False) for r in c.records]
    assert rec["v"] == [123456789012345678901234567890]  # an int, as the standard library reads it


def test_probe_errors_are_the_exact_paths(tmp_path):
    def key_frames(flags, p, offset):  # the reader's check of is_key_frame
        bad = [i for i, f in enumerate(flags) if not isinstance(f, bool)]
        if bad:
            raise common.IngestError(p, "k", f"record {offset + bad[0]}: expected true/false")
        return flags
    flt = RecordFilter("k", bool, key_frames)
    p = tmp_path / "t.json"
    _write(p, '[{"k": true}, {"k": "yes"}]')
    with pytest.raises(common.IngestError, match="record 1: expected true/false"):
        list(iter_json_records(p, 1 << 20, flt, progress=False))
    _write(p, '[{"k": true}, {"j": false, "token": "t1"}]')
    with pytest.raises(common.IngestError, match=r"field 'k': missing in record 1 \(token 't1'\)"):
        list(iter_json_records(p, 1 << 20, flt, progress=False))
    _write(p, '[{"k": true}, 7]')
    with pytest.raises(common.IngestError, match="record 1 is not a JSON object"):
        list(iter_json_records(p, 1 << 20, flt, progress=False))
    _write(p, '[\n{"k": true},\n{"k": tru}\n]')
    with pytest.raises(common.IngestError, match="line 3"):
        list(iter_json_records(p, 1 << 20, flt, progress=False))


def test_bad_utf8_in_a_skipped_record_is_not_accepted(tmp_path):
    """msgspec does not check UTF-8 in what it skips: such a chunk goes the exact path, which
    rejects it with an IngestError naming the file and the byte's offset and line (not a
    UnicodeDecodeError traceback), in the last chunk, a middle chunk and a whole-file load."""
    p = tmp_path / "t.json"
    body = b'[{"k": true},\n {"k": false, "s": "\xff"}]'
    p.write_bytes(body)
    bad = body.index(0xFF)
    where = rf"{p.name}.*offset {bad} \(line 2\).*UTF-8"
    with pytest.raises(common.IngestError, match=where):
        list(iter_json_records(p, 1 << 20, FLAG, progress=False))
    with pytest.raises(common.IngestError, match=where):
        list(common.iter_json_array(p, 1 << 20, progress=False))
    with pytest.raises(common.IngestError, match=where):
        common.load_json(p)
    p.write_bytes(body[:-1] + b',\n' + b',\n'.join([b'{"k": true}'] * 50) + b']')  # bad record in a middle chunk
    with pytest.raises(common.IngestError, match=where):
        list(common.iter_json_array(p, 64, progress=False))


@pytest.mark.parametrize("body", [
    '[{"t": "a", "v": [1, 2, 3]}, {"t": "b", "v": [-0, 0.1, 9007199254740993]}]',
    '[{"t": "a", "v": [true, 2, 3]}]',  # bool: exact path
    '[{"t": "a", "v": [null, 2, 3]}]',  # null: exact path
    '[{"t": 5, "v": [1, 2, 3]}]',  # not a string: exact path
    '[{"t": "a", "v": [1, 2]}, {"t": "b", "v": "xyz"}]',
])
def test_typed_columns_equal_the_exact_columns(tmp_path, body):
    p = tmp_path / "t.json"
    _write(p, body)
    shape = {"t": str, "v": list[float]}
    chunks = list(iter_json_records(p, 1 << 20, shape=shape, progress=False))
    recs = json.loads(body)
    assert sum(c.n for c in chunks) == len(recs)
    got = {f: [x for c in chunks for x in c.column(f, p, 0)] for f in shape}
    assert got["t"] == [r["t"] for r in recs]
    want = [r["v"] for r in recs]
    if all(isinstance(v, list) for v in want):  # what the reader's converter makes of them
        a, bad = common.float_matrix(got["v"], 2)
        b, bad2 = common.float_matrix(want, 2)
        assert a.tobytes() == b.tobytes() and (bad == bad2).all()  # -0 is +0.0, as numpy reads the int
    else:
        assert got["v"] == want


JSON_CASES = [
    b"[18446744073709551621, -9223372036854775809, 18446744073709551615, -0, -0.0, 1E5]",
    b"[1e400, -1e400, 0.1e-400, 1.7976931348623157e308]",  # beyond the float range: inf
    b'[NaN, Infinity, -Infinity]',
    b'{"a": 1, "a": 2, "b": "\\ud800", "c": "\\u00e9\\n", "d": 123456789012345678901234567890.5}',
    b"\xef\xbb\xbf[1]",  # a UTF-8 byte order mark
]


@pytest.mark.parametrize("text", JSON_CASES)
def test_parse_json_reads_what_the_standard_library_reads(text):
    """Integers of any size stay exact (orjson, the parser before, made 2**64 + 5 a float)."""
    got, want = common._parse_json(text), json.loads(text)
    assert repr(got) == repr(want)  # repr: 1 == 1.0, nan != nan and -0.0 == 0.0 would hide a change
    assert repr(common._parse_json(memoryview(text))) == repr(want)


def test_long_int_in_every_record_path_stays_exact(tmp_path):
    """A 20-digit integer read through each path: load_json, iter_json_records without a filter,
    with a filter keeping every record of the chunk, and with one dropping some."""
    big = 2**64 + 5
    p = tmp_path / "t.json"
    _write(p, f'[{{"k": true, "v": {big}}}, {{"k": true, "v": -{big}}}, {{"k": false, "v": 1}}]')
    assert [r["v"] for r in common.load_json(p)] == [big, -big, 1]
    every = [r["v"] for c in iter_json_records(p, 1 << 20, progress=False) for r in c.records]
    assert every == [big, -big, 1] and all(type(v) is int for v in every)
    keep_all = RecordFilter("k", bool, lambda flags, path, offset: [True] * len(flags))
    assert [r["v"] for c in iter_json_records(p, 1 << 20, keep_all, progress=False) for r in c.records] == [big, -big, 1]
    assert [r["v"] for c in iter_json_records(p, 1 << 20, FLAG, progress=False) for r in c.records] == [big, -big]


def test_gc_paused_restores_the_collector():
    assert gc.isenabled()
    with gc_paused():
        assert not gc.isenabled()
    assert gc.isenabled()
    gc.disable()
    try:
        with gc_paused():
            pass
        assert not gc.isenabled()
    finally:
        gc.enable()
    with pytest.raises(RuntimeError), gc_paused():
        raise RuntimeError
    assert gc.isenabled()
