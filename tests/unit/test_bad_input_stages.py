"""Hostile and careless input to the data stages after ingest (issue 26): extract, split, stats,
render.  Each case goes through the stage script and asserts the message or the quarantine row AND
the good data's counts; no traceback reaches the user, the message names the file and the record.

The releases are the small hand-made ones of ``test_bad_input`` (``real_data``): 10 Euro-PVI
sequences of 50 frames, 3 pedestrians each.
"""
from __future__ import annotations

import copy
import errno
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml
from real_data import REPO, Clock, europvi_release

from pvi.data.windows import Windows
from pvi.formats.ingest import main as ingest_main
from pvi.params import load_params

PARAMS = load_params(REPO / "params.yaml")
EU_CLOCK = Clock(period_s=0.1)


def stage(name: str, *args, cwd: Path = REPO, env: dict | None = None) -> subprocess.CompletedProcess:
    """``pipeline/<name>.py args`` in a subprocess (the user's view: exit code and stderr)."""
    return subprocess.run([sys.executable, str(REPO / "pipeline" / f"{name}.py"), *map(str, args)], cwd=cwd,
                          capture_output=True, text=True, env=env)


def load(root: Path, stem: str) -> dict:
    return json.loads((root / f"{stem}.json").read_text())


def save(root: Path, stem: str, doc: dict) -> None:
    (root / f"{stem}.json").write_text(json.dumps(doc))


def ingested(tmp: Path, edit=None, params: dict | None = None) -> Path:
    """A Euro-PVI release (``edit(root)`` applied) through ingest: the interim folder."""
    w = europvi_release(tmp / "eu", EU_CLOCK, seed=5)
    if edit is not None:
        edit(w.root)
    out = tmp / "interim"
    assert ingest_main("europvi", str(w.root), str(out), params or PARAMS, strict=False) == 0
    return out


def windows_of(out: Path) -> tuple[Windows, dict, pd.DataFrame]:
    q = out / "quarantine.csv"  # (written since issue 26: the fixture runs on the code before too)
    return (Windows.load(out), json.loads((out / "summary.json").read_text()),
            pd.read_csv(q) if q.exists() else pd.DataFrame(columns=["file", "field", "record", "reason", "action"]))


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    """The clean release's windows (the counts every case compares with)."""
    tmp = tmp_path_factory.mktemp("clean")
    r = stage("extract", "--dataset", "europvi", "--interim", ingested(tmp), "--out", tmp / "windows")
    assert r.returncode == 0, r.stderr
    w, summary, q = windows_of(tmp / "windows")
    assert summary["n_sequences"] == 10 and len(q) == 0
    return w, summary


def per_sequence(w: Windows) -> dict[str, int]:
    return w.windows.groupby("sequence").size().to_dict()


# ---- 1. bounded allocations ----------------------------------------------------------------------
def _extra_digit(root: Path) -> None:
    """One timestamp of train/2 (its last) with an extra digit: ingest keeps it (an info row)."""
    doc = load(root, "train")
    old = doc["seq_ts_dict"]["2"][-1]
    doc["seq_ts_dict"]["2"][-1] = old + "0"
    doc["ts_anno_dict"][old + "0"] = doc["ts_anno_dict"].pop(old)
    save(root, "train", doc)


def test_timestamp_with_an_extra_digit_drops_its_sequence_with_a_row(tmp_path, clean):
    """Extract asked numpy for a ~1 TiB frame grid (ArrayMemoryError traceback) before."""
    w_clean, s_clean = clean
    interim = ingested(tmp_path, _extra_digit)
    r = stage("extract", "--dataset", "europvi", "--interim", interim, "--out", tmp_path / "windows")
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
    w, summary, q = windows_of(tmp_path / "windows")
    assert list(zip(q["file"], q["field"], q["record"], q["action"], q["severity"])) == [
        (str(interim / "agents.parquet"), "frame", "train/2", "dropped_sequence", "defect")]
    reason = q["reason"].iloc[0]
    assert "exceeds extract.max_sequence_frames = 1000000" in reason and "extra or missing digit" in reason
    assert "train/2" in r.stderr and "dropped" in r.stderr
    good = {k: v for k, v in per_sequence(w_clean).items() if k != "train/2"}
    assert per_sequence(w) == good and summary["n_sequences"] == 9  # the other nine whole
    assert summary["n_targets"] == s_clean["n_targets"] - int(
        w_clean.is_target[w_clean.agent_window[np.isin(w_clean.agent_window, np.flatnonzero(
            w_clean.windows["sequence"] == "train/2"))]].sum())


def test_too_many_instances_for_the_memory_bound_drop_that_sequence(tmp_path, clean):
    """A sequence whose ids change every frame (a careless export): 50 frames x 150 'instances';
    with a small extract.max_sequence_mib it is dropped, named, and the rest extracted."""
    w_clean, _ = clean

    def new_ids(root: Path) -> None:
        doc = load(root, "train")
        for f, ts in enumerate(doc["seq_ts_dict"]["4"]):
            for a in doc["ts_anno_dict"][ts]["annotations"]:
                if a["class"] != "ego":
                    a["inst_id"] = 1000 * (f + 1) + a["inst_id"]
        save(root, "train", doc)

    interim = ingested(tmp_path, new_ids)
    params = copy.deepcopy(PARAMS)
    params["extract"]["max_sequence_mib"] = 1.2  # the clean sequences need ~1.07 MiB, train/4 ~1.36
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params))
    r = stage("extract", "--dataset", "europvi", "--interim", interim, "--out", tmp_path / "windows", cwd=tmp_path)
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
    w, summary, q = windows_of(tmp_path / "windows")
    assert list(zip(q["record"], q["action"])) == [("train/4", "dropped_sequence")]
    assert "instances x 50 frames" in q["reason"].iloc[0] and "extract.max_sequence_mib = 1.2" in q["reason"].iloc[0]
    assert per_sequence(w) == {k: v for k, v in per_sequence(w_clean).items() if k != "train/4"}


def test_every_sequence_too_large_is_a_clear_error(tmp_path):
    interim = ingested(tmp_path)
    params = copy.deepcopy(PARAMS)
    params["extract"]["max_sequence_frames"] = 10  # every sequence spans 50
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params))
    r = stage("extract", "--dataset", "europvi", "--interim", interim, "--out", tmp_path / "windows", cwd=tmp_path)
    assert r.returncode == 1 and "Traceback" not in r.stderr
    assert f"{interim / 'agents.parquet'}: every sequence is too large to extract (10)" in r.stderr
    assert "extract.max_sequence_frames = 10" in r.stderr and not (tmp_path / "windows").exists()


# ---- 4. causes named right -----------------------------------------------------------------------
def _in_ms(root: Path) -> None:
    """Every timestamp in milliseconds (the release's are microseconds)."""
    for stem in ("train", "valtest"):
        doc = load(root, stem)
        doc["ts_anno_dict"] = {str(int(k) // 1000): v for k, v in doc["ts_anno_dict"].items()}
        doc["seq_ts_dict"] = {k: [str(int(t) // 1000) for t in v] for k, v in doc["seq_ts_dict"].items()}
        save(root, stem, doc)


@pytest.mark.parametrize("unit, edit, step, factor", [
    ("ms", None, "100 s", "x 0.001 (0.1 s)"),  # us timestamps read as ms: 'obs_len_s ... not a whole number' before
    ("us", _in_ms, "0.0001 s", "x 1000 (0.1 s)"),  # ms read as us: 'no window has a target; check extract params'
])
def test_wrong_timestamp_unit_names_the_unit_setting_not_the_window_lengths(tmp_path, unit, edit, step, factor):
    params = copy.deepcopy(PARAMS)
    params["datasets"]["europvi"]["timestamp_unit"] = unit
    interim = ingested(tmp_path, edit, params)
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params))
    r = stage("extract", "--dataset", "europvi", "--interim", interim, "--out", tmp_path / "windows", cwd=tmp_path)
    assert r.returncode == 1 and "Traceback" not in r.stderr
    assert f"sequences: field 'dt': the dataset's measured frame step {step} is implausible" in r.stderr, r.stderr
    assert factor in r.stderr and f"check datasets.europvi.timestamp_unit (now {unit!r})" in r.stderr
    assert "obs_len_s" not in r.stderr and "no window has a target" not in r.stderr
    assert not (tmp_path / "windows").exists()
    params["datasets"]["europvi"]["timestamp_unit"] = "auto"  # the fix it names: the same data extracts
    ingested(tmp_path / "fixed", edit, params)
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params))
    r = stage("extract", "--dataset", "europvi", "--interim", tmp_path / "fixed" / "interim", "--out",
              tmp_path / "windows", cwd=tmp_path)
    assert r.returncode == 0 and Windows.load(tmp_path / "windows").windows["sequence"].nunique() == 10


# ---- 2. write errors and full disk ---------------------------------------------------------------
def script(name: str):
    """``pipeline/<name>.py`` as a module (to monkeypatch what it calls)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(f"stage_{name}", REPO / "pipeline" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def tree(folder: Path) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture
def extracted(tmp_path):
    """An interim folder and a first, good windows folder from it (the 'earlier output')."""
    interim = ingested(tmp_path)
    out = tmp_path / "windows"
    r = stage("extract", "--dataset", "europvi", "--interim", interim, "--out", out)
    assert r.returncode == 0, r.stderr
    return interim, out, tree(out)


@pytest.mark.parametrize("err, says", [(errno.ENOSPC, "the disk is full"), (errno.EROFS, "the file system is read-only"),
                                       (errno.EACCES, "permission denied")])
def test_extract_write_error_is_one_message_and_keeps_the_earlier_windows(extracted, monkeypatch, caplog, err, says):
    """np.save's OSError reached the user as a traceback before."""
    interim, out, before = extracted
    real, calls = np.save, []

    def fails_at_the_third(path, arr, *a, **k):
        calls.append(path)
        if len(calls) == 3:
            raise OSError(err, os.strerror(err), str(path))
        real(path, arr, *a, **k)

    monkeypatch.setattr(np, "save", fails_at_the_third)
    monkeypatch.chdir(REPO)
    assert script("extract").main(["--dataset", "europvi", "--interim", str(interim), "--out", str(out)]) == 1
    msg = " ".join(r.getMessage() for r in caplog.records if r.levelname == "ERROR")
    assert f"{out}: cannot write the output: {calls[2]}: [Errno {err}] {says}" in msg
    assert f"an earlier output at {out}, if any, is left as it was" in msg
    assert tree(out) == before and sorted(p.name for p in out.parent.iterdir()) == ["eu", "interim", "windows"]


def test_extract_checks_free_space_before_writing(extracted, monkeypatch, caplog):
    import shutil

    interim, out, before = extracted
    real = shutil.disk_usage
    monkeypatch.setattr(shutil, "disk_usage", lambda p: real(p)._replace(free=1000))  # 1000 bytes free
    monkeypatch.setattr(np, "save", lambda *a, **k: pytest.fail("written without enough free space"))
    monkeypatch.chdir(REPO)
    assert script("extract").main(["--dataset", "europvi", "--interim", str(interim), "--out", str(out)]) == 1
    msg = " ".join(r.getMessage() for r in caplog.records if r.levelname == "ERROR")
    assert f"{out}: not enough free space for the windows: needs ~" in msg and "1000 bytes free" in msg
    assert tree(out) == before


# ---- render --------------------------------------------------------------------------------------
@pytest.fixture
def sensors(tmp_path):
    """The synthetic sensor dataset of test_sensors_render (3 sequences x 2 frames, one pedestrian
    in view of camera and lidar), its interim and windows folders, and a first good render output."""
    from test_sensors_render import synthetic, write_windows

    from pvi.formats.common import write_tables

    raw = tmp_path / "raw"
    tables, rows = synthetic(raw)
    write_tables(tables, tmp_path / "interim")
    windows = write_windows(tmp_path / "windows", rows)
    args = ["--dataset", "europvi", "--windows", windows, "--interim", tmp_path / "interim", "--raw", raw]
    out = tmp_path / "features"
    r = stage("render", *args, "--out", out)
    assert r.returncode == 0, r.stderr
    idx = pd.read_parquet(out / "index.parquet")
    assert len(idx) == 6 and idx["in_view"].all() and idx["has_lidar"].all()
    return tmp_path, tables, rows, [str(a) for a in args], out


def test_render_checks_its_inputs_before_touching_the_earlier_output(sensors):
    """It deleted the earlier output first before, then failed on the missing windows."""
    tmp, _, _, args, out = sensors
    before = tree(out)
    (tmp / "windows" / "windows.parquet").unlink()
    r = stage("render", *args, "--out", out)
    assert r.returncode == 1 and "Traceback" not in r.stderr
    assert f"{tmp / 'windows' / 'windows.parquet'}: not found (run the extract stage)" in r.stderr, r.stderr
    assert tree(out) == before and sorted(p.name for p in tmp.iterdir() if p.name.startswith(".")) == []


def test_render_out_is_a_file_or_a_foreign_folder(sensors):
    tmp, _, _, args, _ = sensors
    (tmp / "a_file").write_text("x")
    mine = tmp / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep me")
    for out, msg in ((tmp / "a_file", "output folder expected, but a file is there"),
                     (tmp / "a_file" / "sub", "is a file, not a folder"),
                     (mine, "no earlier output of this stage")):
        r = stage("render", *args, "--out", out)
        assert r.returncode == 1 and "Traceback" not in r.stderr and f"render: {out}: " in r.stderr and msg in r.stderr
    assert (tmp / "a_file").read_text() == "x" and (mine / "notes.txt").read_text() == "keep me"


def test_render_out_with_unusual_characters(sensors):
    tmp, _, _, args, out = sensors
    odd = tmp / "fé atures 'x' $HOME;[1]"
    r = stage("render", *args, "--out", odd)
    assert r.returncode == 0, r.stderr
    assert tree(odd) == tree(out)


@pytest.mark.parametrize("err, says", [(errno.ENOSPC, "the disk is full"), (errno.EROFS, "the file system is read-only")])
def test_render_write_error_is_one_message_and_keeps_the_earlier_output(sensors, monkeypatch, caplog, err, says):
    """The memory-mapped arrays died of SIGBUS on a full disk before (exit 135, no message)."""
    tmp, _, _, args, out = sensors
    before = tree(out)
    real, calls = os.pwrite, []

    def fails_at_the_third(fd, data, offset):
        calls.append(fd)
        if len(calls) == 3:
            raise OSError(err, os.strerror(err))
        return real(fd, data, offset)

    monkeypatch.setattr(os, "pwrite", fails_at_the_third)
    monkeypatch.chdir(REPO)
    assert script("render").main([*args, "--out", str(out)]) == 1
    msg = " ".join(r.getMessage() for r in caplog.records if r.levelname == "ERROR")
    assert f"{out}: cannot write the output: " in msg and f".npy: [Errno {err}] {says}" in msg, msg
    assert f"an earlier output at {out}, if any, is left as it was" in msg
    assert tree(out) == before and sorted(p.name for p in tmp.iterdir() if p.name.startswith(".")) == []


def test_render_checks_free_space_before_writing(sensors, monkeypatch, caplog):
    import shutil

    tmp, _, _, args, out = sensors
    before = tree(out)
    real = shutil.disk_usage
    monkeypatch.setattr(shutil, "disk_usage", lambda p: real(p)._replace(free=100_000))  # < 6 x 28 KB
    monkeypatch.chdir(REPO)
    assert script("render").main([*args, "--out", str(out)]) == 1
    msg = " ".join(r.getMessage() for r in caplog.records if r.levelname == "ERROR")
    assert "not enough free space for the render outputs: needs ~" in msg and "97.7 KiB free" in msg, msg
    assert tree(out) == before


SLOW_WORKER = """
import runpy, sys, time
import {module} as m
def slow(*args):
    time.sleep(60)
slow.__module__, slow.__qualname__ = m.__name__, "{func}"
m.{func} = slow
sys.argv = sys.argv[1:]
runpy.run_path(sys.argv[0], run_name="__main__")
"""


def _kill_stage_and_check_its_workers(stage_name: str, module: str, func: str, stage_args: list, settle_s: float) -> None:
    """Run pipeline/<stage_name>.py with its per-task worker function ``module.func`` replaced by a
    60 s sleep, wait for its 2 worker processes, SIGKILL the stage process (as SIGBUS or the OOM
    killer would) and assert that the workers die with it."""
    script = SLOW_WORKER.format(module=module, func=func)
    p = subprocess.Popen([sys.executable, "-c", script, str(REPO / "pipeline" / f"{stage_name}.py"),
                          *map(str, stage_args)], cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    workers: list[int] = []
    try:
        deadline = time.monotonic() + 60
        while len(workers) < 2 and time.monotonic() < deadline:
            time.sleep(0.2)
            workers = _children(p.pid)
        assert len(workers) == 2, f"the {stage_name} workers did not start"
        time.sleep(settle_s)  # (the initializer has run)
        p.send_signal(signal.SIGKILL)
        p.wait()
        deadline = time.monotonic() + 10
        while any(_alive(w) for w in workers) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not any(_alive(w) for w in workers), f"{stage_name} workers outlived the stage process"
    finally:
        for w in workers:  # (only the processes this test started)
            if _alive(w):
                os.kill(w, signal.SIGKILL)
        if p.poll() is None:
            p.kill()


def _children(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_render_workers_die_with_the_stage_process(sensors):
    """Render killed (SIGBUS, OOM killer) left its two worker processes running before."""
    tmp, _, _, args, out = sensors
    before = tree(out)
    _kill_stage_and_check_its_workers("render", "pvi.sensors.render", "_render_sequence", [*args, "--out", out], 1.0)
    assert tree(out) == before  # the earlier output whole; the killed run's temporary folder beside it ...
    r = stage("render", *args, "--out", out)
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in tmp.iterdir() if p.name.startswith(".")) == []  # ... removed by the next run


def test_annotations_and_poses_in_different_frames_is_a_defect_row(sensors):
    """UTM-scale annotations with local ego poses: every target out of view with an all-zero BEV,
    and no row anywhere before."""
    from test_sensors_render import write_windows

    from pvi.formats.common import write_tables

    tmp, tables, rows, _, _ = sensors
    ag = tables.agents.copy()
    shifted = ag["sequence"] == "train/1"
    ag.loc[shifted, "x"] += 650_000.0  # this sequence's annotations in UTM, its poses local
    ag.loc[shifted, "y"] += 5_640_000.0
    import dataclasses
    write_tables(dataclasses.replace(tables, agents=ag), tmp / "utm" / "interim")
    windows = write_windows(tmp / "utm" / "windows", rows)
    params = copy.deepcopy(PARAMS)
    params["render"]["frame_check"] = {"min_targets": 2, "range_m": 200.0, "far_share": 0.5}  # (2 targets a sequence)
    (tmp / "params.yaml").write_text(yaml.safe_dump(params))
    out = tmp / "utm" / "features"
    r = stage("render", "--dataset", "europvi", "--windows", windows, "--interim", tmp / "utm" / "interim",
              "--raw", tmp / "raw", "--out", out, cwd=tmp)
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
    q = pd.read_csv(out / "quarantine.csv")
    sensors_pq = str(tmp / "utm" / "interim" / "sensors.parquet")
    assert list(zip(q["file"], q["field"], q["record"], q["action"], q["severity"])) == [
        (sensors_pq, "ego_translation", "train/1", "kept", "defect")]
    reason = q["reason"].iloc[0]
    assert reason.startswith("2 of its 2 targets with a sensor record are farther than render.frame_check.range_m = 200 m")
    assert "2 of 2 with a camera image are out of its view, 2 of 2 with a sweep have an empty BEV" in reason
    assert "annotations and the ego poses are likely not in the same frame" in reason
    assert "train/1" in r.stderr and "not in the same frame" in r.stderr  # also said on the terminal
    idx = pd.read_parquet(out / "index.parquet")
    good = idx[idx["sequence"] != "train/1"]
    assert len(idx) == 6 and good["in_view"].all() and (good["bev_points"] > 0).all()  # the others intact
    assert not idx.loc[idx["sequence"] == "train/1", "in_view"].any()


# ---- 6. empty inputs, write errors of split and stats ----------------------------------------------
@pytest.fixture
def no_sequences(tmp_path):
    """Interim tables with zero rows (every sequence dropped at ingest) under <tmp>/interim/europvi."""
    from pvi.data import schema

    d = tmp_path / "interim" / "europvi"
    d.mkdir(parents=True)
    for t in ("sequences", "frames", "agents", "sensors", "calibrations", "quarantine"):
        schema.empty(t).to_parquet(d / f"{t}.parquet", index=False)
    return d


@pytest.mark.parametrize("name, out, says", [
    ("extract", "windows", "nothing to extract"),  # named no file before
    ("split", "splits.parquet", "nothing to split"),  # 'No objects to concatenate' before
    ("stats", "stats.json", "no statistics of europvi"),  # wrote all-None statistics, exit 0, before
])
def test_zero_sequences_after_ingest_is_an_error_naming_the_table(no_sequences, tmp_path, name, out, says):
    args = (["--interim", no_sequences.parent, "--processed", tmp_path / "processed", "--figures", tmp_path / "fig"]
            if name == "stats" else ["--dataset", "europvi", "--interim", no_sequences])
    r = stage(name, *args, "--out", tmp_path / out)
    assert r.returncode == 1 and "Traceback" not in r.stderr
    assert (f"{no_sequences / 'sequences.parquet'}: no sequences (ingest kept none: see "
            f"{no_sequences / 'quarantine.csv'}); {says}") in r.stderr, r.stderr
    assert not (tmp_path / out).exists()


def test_split_write_error_is_one_message_and_keeps_the_earlier_file(tmp_path, monkeypatch, caplog):
    interim = ingested(tmp_path)
    params = copy.deepcopy(PARAMS)
    params["split"]["europvi_require_all_val_ids"] = False  # (a small release: 2 of the 100 val ids)
    params["datasets"]["europvi"]["val_ids"] = str(REPO / params["datasets"]["europvi"]["val_ids"])
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params))
    out = tmp_path / "splits.parquet"
    r = stage("split", "--dataset", "europvi", "--interim", interim, "--out", out, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    before = out.read_bytes()

    def full(self, path, *a, **k):
        Path(path).write_bytes(b"PAR1 half")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))

    monkeypatch.setattr(pd.DataFrame, "to_parquet", full)
    monkeypatch.chdir(tmp_path)
    assert script("split").main(["--dataset", "europvi", "--interim", str(interim), "--out", str(out)]) == 1
    msg = " ".join(r.getMessage() for r in caplog.records if r.levelname == "ERROR")
    assert f"{out}: cannot write the output: " in msg and "[Errno 28] the disk is full" in msg, msg
    assert out.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["eu", "interim", "params.yaml", "splits.parquet"]


@pytest.fixture
def stats_inputs(tmp_path):
    interim = tmp_path / "interim"
    ingested(tmp_path / "x")
    (tmp_path / "x" / "interim").rename(tmp_path / "europvi")
    interim.mkdir()
    (tmp_path / "europvi").rename(interim / "europvi")
    return interim


def test_stats_figure_write_error_keeps_the_earlier_figures(stats_inputs, tmp_path, monkeypatch, caplog):
    """The figures were written in place: a failure left a half PNG and a traceback before."""
    from pvi.data import stats

    fig, out = tmp_path / "figures", tmp_path / "stats.json"
    args = ["--interim", stats_inputs, "--processed", tmp_path / "processed", "--figures", fig, "--out", out]
    r = stage("stats", *args)
    assert r.returncode == 0, r.stderr
    (fig / "sensor_samples.png").write_bytes(b"another stage's figure")
    before, json_before = tree(fig), out.read_bytes()

    def full(*a, **k):
        path = a[1]
        Path(path).write_bytes(b"\x89PNG half")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))

    monkeypatch.setattr(stats, "plot_accel_vs_distance", full)
    monkeypatch.chdir(REPO)
    assert script("stats").main([str(a) for a in args]) == 1
    msg = " ".join(r.getMessage() for r in caplog.records if r.levelname == "ERROR")
    assert "cannot write the output: " in msg and "[Errno 28] the disk is full" in msg and str(fig) in msg, msg
    assert tree(fig) == before and out.read_bytes() == json_before  # no half PNG, the JSON not half-new


def test_stats_out_is_a_folder(stats_inputs, tmp_path):
    (tmp_path / "a_folder").mkdir()
    r = stage("stats", "--interim", stats_inputs, "--processed", tmp_path / "p", "--figures", tmp_path / "f",
              "--out", tmp_path / "a_folder")
    assert r.returncode == 1 and "Traceback" not in r.stderr
    assert f"stats: {tmp_path / 'a_folder'}: output file expected, but a folder is there" in r.stderr, r.stderr


def test_jpeg_header_claiming_a_huge_image_is_refused_before_decoding(sensors):
    """A JPEG whose frame header says 30000 x 30000 had the decoder allocate 2.7 GB before finding
    the size differs from the calibration's; now the header is read first (a quarantine row)."""
    tmp, _, _, args, _ = sensors
    jpg = tmp / "raw" / "sensors" / "train" / "1" / "camera" / "0.jpg"
    blob = bytearray(jpg.read_bytes())
    i = 2
    while blob[i + 1] not in (0xC0, 0xC1, 0xC2):  # walk the markers to the frame header
        i += 2 + int.from_bytes(blob[i + 2:i + 4], "big")
    blob[i + 5:i + 9] = (30000).to_bytes(2, "big") * 2
    jpg.write_bytes(bytes(blob))
    out = tmp / "features2"
    r = stage("render", *args, "--out", out)
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
    q = pd.read_csv(out / "quarantine.csv")
    assert list(zip(q["file"], q["field"], q["record"], q["action"])) == [
        (str(jpg), "image_size", "train/1/0/camera", "zeroed")]
    assert q["reason"].iloc[0].startswith("image is 30000x30000 (JPEG frame header), the calibration says")
    idx = pd.read_parquet(out / "index.parquet")
    assert idx["has_camera"].sum() == 5 and idx["has_lidar"].all()  # the other five crops, every BEV


def test_stats_on_an_implausible_frame_step_names_the_unit_setting(stats_inputs, tmp_path):
    """dt 1e-7 s (timestamps in us read as ns): the 0.5 s smoothing window was 5,000,001 frames, a
    10-million-row padding looped over that many times (hours) before."""
    seqs = pd.read_parquet(stats_inputs / "europvi" / "sequences.parquet")
    seqs["dt"] = 1e-7
    seqs.to_parquet(stats_inputs / "europvi" / "sequences.parquet", index=False)
    out = tmp_path / "stats.json"
    r = subprocess.run([sys.executable, str(REPO / "pipeline" / "stats.py"), "--interim", str(stats_inputs),
                        "--processed", str(tmp_path / "p"), "--figures", str(tmp_path / "f"), "--out", str(out)],
                       cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "Traceback" not in r.stderr
    assert (f"{stats_inputs / 'europvi' / 'sequences.parquet'}: field 'dt': the measured frame step 1e-07 s is "
            f"implausible") in r.stderr and "check datasets.europvi.timestamp_unit" in r.stderr, r.stderr
    assert not out.exists()


def test_smoothing_window_wider_than_every_track_is_bounded():
    """The padding of the smoothed kinematics is bounded by the longest run, not by smooth_s / dt."""
    from pvi.data import interaction

    a = pd.DataFrame({"sequence": "s", "instance": "1", "cls": "ped", "frame": np.arange(40),
                      "x": np.arange(40) * 0.1, "y": 0.0})
    s = pd.DataFrame({"sequence": ["s"], "dt": [1e-7]})
    t0 = time.monotonic()
    k = interaction.kinematics(a, s, smooth_s=0.5)  # a window of 5,000,001 frames
    assert time.monotonic() - t0 < 5 and k["sx"].isna().all() and len(k) == 40
    k = interaction.kinematics(a, s.assign(dt=0.1), smooth_s=0.5)  # 5 frames: unchanged
    assert k["sx"].notna().sum() == 36


# ---- simulate ------------------------------------------------------------------------------------
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_simulate_workers_die_with_the_stage_process(tmp_path):
    _kill_stage_and_check_its_workers("simulate", "pvi.sim.generate", "_write_job",
                                      ["--dataset", "europvi", "--out", tmp_path / "raw", "--workers", "2"], 0.5)


def test_simulate_write_error_is_one_message(tmp_path, monkeypatch, capsys):
    """A write error is one message, and the output is atomic: the earlier raw folder stays whole,
    no half-written folder is left beside it."""
    import pvi.sim.generate as g

    def full(*a, **k):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(tmp_path / "raw" / "train.json"))

    earlier = tmp_path / "raw"
    earlier.mkdir()
    (earlier / "train.json").write_text("[]")
    monkeypatch.setattr(g, "_run", full)  # (where the per-sequence workers write)
    monkeypatch.chdir(REPO)
    assert script("simulate").main(["--dataset", "europvi", "--out", str(tmp_path / "raw"), "--workers", "1"]) == 2
    err = capsys.readouterr().err
    assert (f"simulate: error: {tmp_path / 'raw'}: cannot write the output: {tmp_path / 'raw' / 'train.json'}: "
            f"[Errno 28] the disk is full; nothing was written") in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["raw"] and (earlier / "train.json").read_text() == "[]"


def test_split_without_targets_is_a_warning_with_the_counts(stats_inputs, tmp_path, clean):
    """A split whose sequences have no window with a target (here: val names sequences the windows
    do not hold) passed without a word before; training / evaluating on it means nothing."""
    w_clean, _ = clean
    proc = tmp_path / "processed" / "europvi"
    proc.mkdir(parents=True)
    w_clean.save(proc / "windows")
    seqs = sorted(set(w_clean.windows["sequence"]))
    pd.DataFrame({"sequence": seqs + ["gone/1"], "split": ["train"] * 8 + ["test"] * 2 + ["val"]}).to_parquet(
        proc / "splits.parquet", index=False)
    r = stage("stats", "--interim", stats_inputs, "--processed", tmp_path / "processed", "--figures",
              tmp_path / "f", "--out", tmp_path / "stats.json")
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
    assert f"{proc / 'splits.parquet'}: split(s) ['val'] hold no prediction target" in r.stderr, r.stderr
    s = json.loads((tmp_path / "stats.json").read_text())["europvi"]["splits"]
    assert s["val"]["targets"] == 0 and s["train"]["targets"] + s["test"]["targets"] == int(w_clean.is_target.sum())


@pytest.mark.parametrize("name", ["extract", "render"])
def test_read_only_parent_of_out_is_reported_before_reading(tmp_path, monkeypatch, caplog, name):
    ro = tmp_path / "ro"
    ro.mkdir()
    real = os.access  # root may write anywhere: report what the mode says
    monkeypatch.setattr(os, "access", lambda p, mode: False if Path(p) == ro else real(p, mode))
    out = ro / "new" / "out"
    missing = tmp_path / "no_input"
    args = (["--dataset", "europvi", "--interim", str(missing)] if name == "extract" else
            ["--dataset", "europvi", "--windows", str(missing), "--interim", str(missing), "--raw", str(missing)])
    monkeypatch.chdir(REPO)
    assert script(name).main([*args, "--out", str(out)]) == 1
    msg = " ".join(r.getMessage() for r in caplog.records if r.levelname == "ERROR")
    assert f"{out}: cannot create the output folder: {ro} is not writable" in msg and "no_input" not in msg, msg
    assert list(ro.iterdir()) == []


def test_render_windows_without_targets_or_with_a_truncated_array(sensors):
    """No target: an empty render output, exit 0, before; a truncated is_target.npy: 'EOF: reading
    array header' naming no file."""
    from test_sensors_render import write_windows

    tmp, _, rows, args, out = sensors
    before = tree(out)
    w = write_windows(tmp / "w_none", rows.assign(is_target=False))
    r = stage("render", *args[:2], "--windows", w, *args[4:], "--out", out)
    assert r.returncode == 1 and "Traceback" not in r.stderr
    assert f"{w / 'is_target.npy'}: the windows hold no prediction target: nothing to render" in r.stderr, r.stderr
    w = write_windows(tmp / "w_cut", rows)
    (w / "is_target.npy").write_bytes((w / "is_target.npy").read_bytes()[:100])
    r = stage("render", *args[:2], "--windows", w, *args[4:], "--out", out)
    assert r.returncode == 1 and "Traceback" not in r.stderr
    assert f"{w / 'is_target.npy'}: unreadable array: " in r.stderr and "re-run the extract stage" in r.stderr
    assert tree(out) == before


def test_truncated_windows_array_is_named(clean, tmp_path):
    w_clean, _ = clean
    w_clean.save(tmp_path / "windows")
    (tmp_path / "windows" / "fut.npy").write_bytes((tmp_path / "windows" / "fut.npy").read_bytes()[:64])
    with pytest.raises(ValueError, match=r"windows/fut.npy: unreadable array: .*re-run the extract stage"):
        Windows.load(tmp_path / "windows")


def test_contact_sheet_out_is_a_folder_or_the_splits_missing(sensors):
    tmp, _, _, args, out = sensors
    (tmp / "a_folder").mkdir()
    sheet = ["--sheet", "--features", out, "--splits", tmp / "no_splits.parquet"]
    r = stage("render", *args, *sheet, "--out", tmp / "a_folder")
    assert r.returncode == 1 and "Traceback" not in r.stderr
    assert f"render: {tmp / 'a_folder'}: output file expected, but a folder is there" in r.stderr, r.stderr
    r = stage("render", *args, *sheet, "--out", tmp / "sheet.png")
    assert r.returncode == 1 and "Traceback" not in r.stderr
    assert f"render: {tmp / 'no_splits.parquet'}: not found (run the split stage)" in r.stderr, r.stderr
    assert not (tmp / "sheet.png").exists()


def test_stats_leaves_a_sequence_spanning_1e11_frames_out_of_the_hours(tmp_path):
    """The extra-digit timestamp made Table 1 say 3.9 million hours before."""
    out = {}
    for name, edit in (("clean", None), ("digit", _extra_digit)):
        interim = ingested(tmp_path / name, edit)
        (tmp_path / name / "i").mkdir()
        interim.rename(tmp_path / name / "i" / "europvi")
        r = stage("stats", "--interim", tmp_path / name / "i", "--processed", tmp_path / name / "p",
                  "--figures", tmp_path / name / "f", "--out", tmp_path / name / "stats.json")
        assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
        out[name] = (json.loads((tmp_path / name / "stats.json").read_text())["europvi"]["table1"], r.stderr)
    (clean, _), (digit, err) = out["clean"], out["digit"]
    assert digit["hours"] == pytest.approx(clean["hours"] * 9 / 10, rel=1e-3)  # the other nine sequences
    assert digit["sequences"] == clean["sequences"] == 10 and digit["ped_tracks"] == clean["ped_tracks"]
    assert ("frames.parquet: 1 sequence(s) span more than extract.max_sequence_frames = 1000000 frames and are "
            "left out of the hours (extract drops them too): train/2 (140195784173 frames)") in err, err


def test_huge_sensor_file_is_quarantined_unread(sensors):
    """A 300 MB (sparse) file as a lidar sweep was read whole into a worker's memory before."""
    tmp, _, _, args, _ = sensors
    pcd = tmp / "raw" / "sensors" / "train" / "0" / "lidar" / "1.pcd"
    with open(pcd, "wb") as f:
        f.truncate(300 * 2**20)
    out = tmp / "features2"
    r = stage("render", *args, "--out", out)
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
    q = pd.read_csv(out / "quarantine.csv")
    assert list(zip(q["file"], q["field"], q["record"], q["action"])) == [(str(pcd), "file", "train/0/1/lidar", "zeroed")]
    assert q["reason"].iloc[0] == (f"{300 * 2**20} bytes is larger than render.max_sensor_file_mb = 256 MB: not the "
                                   f"sensor file of one frame")
    idx = pd.read_parquet(out / "index.parquet")
    assert idx["has_lidar"].sum() == 5 and idx["has_camera"].all()
