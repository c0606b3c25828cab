"""Hostile and careless input, round two (issue 26), the ingest half: each case goes through the
ingest stage (``pvi.formats.ingest.main``, the library side of ``pipeline/ingest.py``, or the
script itself where a traceback could escape) and asserts the message or the quarantine row AND the
good data's counts.

The releases are the small hand-made ones of ``test_bad_input`` (``real_data``): Euro-PVI 10
sequences x 50 frames x 3 pedestrians; nuScenes 6 scenes x 16 samples x 3 pedestrians.
"""
from __future__ import annotations

import copy
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from real_data import REPO, Clock, europvi_release, nuscenes_release

from pvi.data.tracks import read_interim
from pvi.formats import build_reader
from pvi.formats.ingest import main as ingest_main
from pvi.formats.ingest import reader_options
from pvi.params import load_params

PARAMS = load_params(REPO / "params.yaml")
EU_CLOCK = Clock(period_s=0.1)
NU_CLOCK = Clock(period_s=0.5)
CLEAN_EU = (10, 30, 500)  # sequences, non-ego tracks, frames
CLEAN_NU = (6, 18, 96)


def read(ds: str, root: Path, **over):
    return build_reader(ds, **(reader_options(PARAMS, ds) | over)).read(root)


def counts(t) -> tuple[int, int, int]:
    """(sequences, tracks without the ego, frames)."""
    a = t.agents[t.agents["instance"] != "ego"]
    return len(t.sequences), a.groupby(["sequence", "instance"]).ngroups, len(t.frames)


def out_counts(out: Path) -> tuple[int, int, int]:
    """``counts`` of the tables ingest wrote."""
    t = read_interim(out)
    a = t["agents"][t["agents"]["instance"] != "ego"]
    return len(t["sequences"]), a.groupby(["sequence", "instance"]).ngroups, len(t["frames"])


def quarantine(out: Path) -> pd.DataFrame:
    return pd.read_csv(out / "quarantine.csv", keep_default_na=False)


def load(root: Path, stem: str) -> dict:
    return json.loads((root / f"{stem}.json").read_text())


def save(root: Path, stem: str, doc: dict) -> None:
    (root / f"{stem}.json").write_text(json.dumps(doc))


def ingest(ds: str, root: Path, out: Path, capsys, params=PARAMS, strict=False) -> tuple[int, str]:
    rc = ingest_main(ds, str(root), str(out), params, strict=strict)
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return rc, err


def script(ds: str, root: Path, out: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "pipeline/ingest.py", "--dataset", ds, "--raw", str(root),
                           "--out", str(out)], cwd=REPO, capture_output=True, text=True)


def with_ingest(**over) -> dict:
    p = copy.deepcopy(PARAMS)
    p["ingest"].update(over)
    return p


@pytest.fixture
def eu(tmp_path):
    w = europvi_release(tmp_path / "eu", EU_CLOCK, seed=5)
    assert counts(read("europvi", w.root)) == CLEAN_EU
    return w


@pytest.fixture
def nu(tmp_path):
    w = nuscenes_release(tmp_path / "nu", NU_CLOCK, seed=6)
    assert counts(read("nuscenes", w.root)) == CLEAN_NU
    return w


def _eth(root: Path) -> Path:
    """Two ETH/UCY files of 20 frames, one pedestrian each."""
    for name, y in (("a", 1.0), ("b", 5.0)):
        f = root / "zara1" / "train" / f"{name}.txt"
        f.parent.mkdir(parents=True, exist_ok=True)
        f.write_text("".join(f"{k * 10}\t1\t{k * 0.5:.3f}\t{y}\n" for k in range(20)))
    return root


# ---- 1. the loss budget -------------------------------------------------------------------------
def test_misspelt_nuscenes_category_fails_the_loss_budget_naming_cause_and_fix(tmp_path, capsys):
    """Exit 0 with every pedestrian read as 'other' before (one 'kept' row said so)."""
    clean = nuscenes_release(tmp_path / "clean", NU_CLOCK, seed=6)
    out = tmp_path / "interim"
    assert ingest("nuscenes", clean.root, out, capsys)[0] == 0 and out_counts(out) == CLEAN_NU
    w = nuscenes_release(tmp_path / "nu", NU_CLOCK, seed=6, category="human.pedestrain.adult")
    rc, err = ingest("nuscenes", w.root, out, capsys)
    assert rc == 1
    assert "loss budget exceeded: kept 0 of 288 annotation rows (100.0% lost), 0 of 18 tracks" in err
    assert "ingest.max_drop_share = 0.05" in err
    assert "1  unknown category (kept), e.g. " + str(w.root / "v1.0-trainval" / "category.json") in err
    assert "'human.pedestrain.adult' is not in the nuScenes taxonomy" in err
    assert "fix: a renamed or misspelt category: map it to its official name in datasets.nuscenes.category_map" in err
    assert "no tables were written" in err and f"the earlier tables in {out} were removed" in err
    assert not out.exists()  # extract cannot run on the clean run's tables
    fixed = copy.deepcopy(PARAMS)
    fixed["datasets"]["nuscenes"]["category_map"] = {"human.pedestrain.adult": "human.pedestrian.adult"}
    assert ingest("nuscenes", w.root, out, capsys, params=fixed)[0] == 0 and out_counts(out) == CLEAN_NU
    accepted = tmp_path / "accepted"  # the budget raised: written, with the row
    assert ingest("nuscenes", w.root, accepted, capsys, params=with_ingest(max_drop_share=1.0))[0] == 0
    q = quarantine(accepted)
    assert out_counts(accepted) == CLEAN_NU and q["reason"].str.startswith("unknown category").sum() == 1


def test_every_annotation_dropped_fails_the_loss_budget(eu, tmp_path, capsys):
    """Every position NaN: exit 0 with no agent at all before."""
    for stem in ("train", "valtest"):
        doc = load(eu.root, stem)
        for entry in doc["ts_anno_dict"].values():
            for a in entry["annotations"]:
                a["pos"][0] = float("nan")
        save(eu.root, stem, doc)
    out = tmp_path / "interim"
    rc, err = ingest("europvi", eu.root, out, capsys)
    assert rc == 1 and not out.exists()
    assert "loss budget exceeded: kept 0 of 1500 annotation rows (100.0% lost), 0 of 30 tracks (100.0% lost)" in err
    assert "2000  non-finite position (dropped_row), e.g. " + str(eu.root / "train.json") in err  # (ego rows too)
    assert "fix: positions are NaN / inf / not numbers: re-export the annotations" in err
    assert "500  missing ego (kept)" in err
    p = with_ingest(max_drop_share=1.0)
    assert ingest("europvi", eu.root, out, capsys, params=p)[0] == 0 and out_counts(out) == (10, 0, 500)


def test_a_loss_within_the_budget_is_written(eu, tmp_path, capsys):
    doc = load(eu.root, "train")
    doc["ts_anno_dict"][doc["seq_ts_dict"]["0"][3]]["annotations"][1]["class"] = "pedestrian"  # 1 of 1500
    save(eu.root, "train", doc)
    out = tmp_path / "interim"
    assert ingest("europvi", eu.root, out, capsys)[0] == 0
    assert out_counts(out) == CLEAN_EU and len(read_interim(out)["agents"]) == 1999
    assert quarantine(out)["reason"].str.startswith("unknown class: 'pedestrian'").sum() == 1


def test_strict_failure_writes_no_tables(eu, tmp_path, capsys):
    """strict wrote the tables and then exited 1 before: extract could run on them."""
    out = tmp_path / "interim"
    assert ingest("europvi", eu.root, out, capsys, strict=True)[0] == 0 and out_counts(out) == CLEAN_EU
    doc = load(eu.root, "train")
    doc["ts_anno_dict"][doc["seq_ts_dict"]["0"][3]]["annotations"][1]["class"] = "pedestrian"
    save(eu.root, "train", doc)
    rc, err = ingest("europvi", eu.root, out, capsys, strict=True)
    assert rc == 1 and "strict mode: 1 quarantine row(s) of severity defect" in err
    assert "no tables were written" in err and "unknown class: 'pedestrian'" in err and not out.exists()


# ---- 2. JSON: duplicate keys, deep nesting ------------------------------------------------------
def test_duplicate_key_in_ts_anno_dict_is_a_defect_row(eu, tmp_path, capsys):
    """The second copy of a frame's entry (empty) silently replaced the first before."""
    path = eu.root / "train.json"
    doc = load(eu.root, "train")
    ts = doc["seq_ts_dict"]["2"][7]
    text = path.read_text()
    text = text.replace(f'"ts_anno_dict": {{', f'"ts_anno_dict": {{"{ts}": {{"annotations": []}}, ', 1)
    text = text[:-2] + f', "{ts}": {{"annotations": []}}' + text[-2:]  # and once more at the end
    path.write_text(text)
    out = tmp_path / "interim"
    assert ingest("europvi", eu.root, out, capsys)[0] == 0
    q = quarantine(out)
    dup = q[q["reason"].str.startswith("duplicate key")]
    assert list(zip(dup["file"], dup["field"], dup["record"], dup["action"], dup["severity"])) == [
        (str(path), ts, f"{ts} x3", "kept", "defect")]
    assert f"'{ts}' appears 3 times in one JSON object; only its last value is read" in dup["reason"].iloc[0]
    assert out_counts(out) == CLEAN_EU and len(read_interim(out)["agents"]) == 2000 - 4  # that frame's 4


def test_duplicate_key_in_an_annotation_and_in_pose_json(eu, tmp_path, capsys):
    path = eu.root / "train.json"
    path.write_text(path.read_text().replace('"class": "ped"}', '"class": "ped", "class": "bike"}', 1))
    stamps = load(eu.root, "train")["seq_ts_dict"]["1"]
    pose = eu.root / "sensors" / "train" / "1" / "pose.json"
    pose.parent.mkdir(parents=True)
    pose.write_text('{"frame": "world", "frame": "world", "poses": {}}')
    out = tmp_path / "interim"
    assert ingest("europvi", eu.root, out, capsys)[0] == 0
    q = quarantine(out)
    dup = q[q["reason"].str.startswith("duplicate key")]
    assert list(zip(dup["file"], dup["field"], dup["record"])) == [(str(path), "class", "class x2"),
                                                                    (str(pose), "frame", "frame x2")]
    assert out_counts(out) == CLEAN_EU and len(stamps) == 50


@pytest.mark.parametrize("ds", ["europvi", "nuscenes"])
def test_json_nested_100000_deep_is_a_clear_error(eu, nu, tmp_path, ds):
    """A RecursionError traceback before (the standard-library fallback recurses)."""
    deep = "[" * 100_000 + "]" * 100_000
    if ds == "europvi":
        root, path = eu.root, eu.root / "train.json"
        path.write_text('{"seq_ts_dict": {"0": ' + deep + '}, "ts_anno_dict": {}}')
    else:
        root, path = nu.root, nu.root / "v1.0-trainval" / "sample_annotation.json"
        path.write_text('[{"token": "a", "x": ' + deep + '}]')
    r = script(ds, root, tmp_path / "out")
    assert r.returncode == 2 and "Traceback" not in r.stderr and "RecursionError" not in r.stderr
    assert f"{path}: field '-': " in r.stderr and "JSON nested deeper than" in r.stderr


# ---- 3. causes named right ----------------------------------------------------------------------
def test_symlink_loop_is_a_read_error_on_its_path(eu, nu, tmp_path, capsys):
    """ETH/UCY: 'error writing <out>' before; Euro-PVI / nuScenes: 'file not found' / 'missing table'."""
    eth = _eth(tmp_path / "eth")
    loop = eth / "zara1" / "train" / "c.txt"
    loop.symlink_to(loop)
    out = tmp_path / "interim"
    rc, err = ingest("ethucy", eth, out, capsys)
    assert rc == 2 and "error writing" not in err
    assert f"{loop}: field '-': symbolic link loop (the link points back at itself): cannot be read" in err
    loop.unlink()
    assert ingest("ethucy", eth, out, capsys)[0] == 0 and out_counts(out) == (2, 2, 40)
    for ds, root, path in (("europvi", eu.root, eu.root / "train.json"),
                           ("nuscenes", nu.root, nu.root / "v1.0-trainval" / "sample.json")):
        path.unlink()
        path.symlink_to(path)
        rc, err = ingest(ds, root, tmp_path / f"o_{ds}", capsys)
        assert rc == 2 and f"{path}: field '-': symbolic link loop" in err
        assert "not found" not in err and "missing" not in err


def test_nan_in_pose_json_is_a_non_finite_pose_value(eu, tmp_path, capsys):
    """Only 'missing ego pose: no pose for this timestamp' before."""
    doc = load(eu.root, "train")
    stamps = doc["seq_ts_dict"]["1"]
    ego = {t: next(a["pos"] for a in doc["ts_anno_dict"][t]["annotations"] if a["inst_id"] == 0) for t in stamps}
    poses = {t: {"translation": ego[t], "rotation": [1.0, 0.0, 0.0, 0.0]} for t in stamps}
    pose = eu.root / "sensors" / "train" / "1" / "pose.json"
    pose.parent.mkdir(parents=True)
    text = json.dumps({"frame": "world", "poses": poses})
    key = f'"{stamps[4]}": {{"translation": ['
    i = text.index(key) + len(key)
    pose.write_text(text[:i] + "NaN" + text[text.index(",", i):])
    out = tmp_path / "interim"
    assert ingest("europvi", eu.root, out, capsys)[0] == 0
    q = quarantine(out)
    assert list(zip(q["file"], q["field"], q["record"], q["action"], q["severity"]))[0] == (
        str(pose), f"poses/{stamps[4]}/translation", f"train/1 @ {stamps[4]}", "kept", "defect")
    assert q["reason"].iloc[0].startswith(f"non-finite pose value: translation[0] = nan at timestamp {stamps[4]}")
    assert out_counts(out) == CLEAN_EU
    yaw = read_interim(out)["frames"].query("sequence == 'train/1'")["ego_yaw"].to_numpy()
    assert np.isnan(yaw[4]) and (np.delete(yaw, 4) == 0.0).all()


# ---- 4. frame consistency -----------------------------------------------------------------------
def test_annotations_and_pose_in_different_frames_is_a_defect_row(eu, tmp_path, capsys):
    """UTM-scale annotations, local poses: no row anywhere before (every crop out of view later)."""
    doc = load(eu.root, "train")
    utm = np.array([594_000.0, 5_634_000.0])
    for entry in doc["ts_anno_dict"].values():
        for a in entry["annotations"]:
            a["pos"][:2] = (np.asarray(a["pos"][:2]) + utm).tolist()
    save(eu.root, "train", doc)
    stamps = doc["seq_ts_dict"]["3"]
    local = {t: next(a["pos"] for a in doc["ts_anno_dict"][t]["annotations"] if a["inst_id"] == 0) for t in stamps}
    poses = {t: {"translation": [p[0] - utm[0], p[1] - utm[1], 0.0], "rotation": [1.0, 0.0, 0.0, 0.0]}
             for t, p in local.items()}
    pose = eu.root / "sensors" / "train" / "3" / "pose.json"
    pose.parent.mkdir(parents=True)
    pose.write_text(json.dumps({"frame": "world", "poses": poses}))
    out = tmp_path / "interim"
    assert ingest("europvi", eu.root, out, capsys)[0] == 0
    q = quarantine(out)
    assert list(zip(q["file"], q["field"], q["record"], q["action"], q["severity"])) == [
        (str(pose), "poses/translation", "train/3", "kept", "defect")]
    e0, p0 = local[stamps[0]], poses[stamps[0]]["translation"]
    assert q["reason"].iloc[0].startswith(
        f"pose frame mismatch: the ego's annotated position ({e0[0]:.6g}, {e0[1]:.6g}) and its pose.json "
        f"translation ({p0[0]:.6g}, {p0[1]:.6g}) at {stamps[0]} are ")
    assert "ingest.europvi.pose_tolerance_m = 2" in q["reason"].iloc[0] and "not in the same frame" in q["reason"].iloc[0]
    assert out_counts(out) == CLEAN_EU
    assert read_interim(out)["frames"].query("sequence == 'train/3'")["ego_yaw"].isna().all()
    poses = {t: {"translation": p, "rotation": [1.0, 0.0, 0.0, 0.0]} for t, p in local.items()}
    pose.write_text(json.dumps({"frame": "world", "poses": poses}))  # the same frame: no row
    assert ingest("europvi", eu.root, out, capsys)[0] == 0 and len(quarantine(out)) == 0


# ---- 5. class names normalised ------------------------------------------------------------------
def test_class_names_are_normalised_before_the_class_map(eu, tmp_path, capsys):
    """' ped', 'PED', 'bike\\n' were dropped as unknown classes before (28 annotations here)."""
    doc = load(eu.root, "train")
    spell = {1: " ped", 2: "PED", 3: "bike\n"}
    n = {s: 0 for s in spell.values()}
    for t in doc["seq_ts_dict"]["0"][:10] + doc["seq_ts_dict"]["1"][:0]:
        for a in doc["ts_anno_dict"][t]["annotations"]:
            if a["inst_id"] in spell and not (a["inst_id"] == 3 and n["bike\n"] == 8):
                a["class"] = spell[a["inst_id"]]
                n[a["class"]] += 1
    save(eu.root, "train", doc)
    assert sum(n.values()) == 28
    out = tmp_path / "interim"
    assert ingest("europvi", eu.root, out, capsys, strict=True)[0] == 0  # info rows only
    q = quarantine(out)
    assert list(zip(q["field"], q["record"], q["action"], q["severity"])) == [
        ("class", repr(s), "kept", "info") for s in sorted(spell.values())]
    assert (q["file"] == str(eu.root / "train.json")).all()
    assert f"normalised name: {'bike' + chr(10)!r} read as 'bike' (white space / case) in 8 record(s)" in q["reason"].tolist()
    a = read_interim(out)["agents"]
    assert out_counts(out) == CLEAN_EU and len(a) == 2000
    assert (a.query("sequence == 'train/0' and instance == '3'")["cls"].value_counts().to_dict()
            == {"ped": 42, "bike": 8})


def test_nuscenes_category_name_with_white_space_and_case_is_normalised(tmp_path, capsys):
    w = nuscenes_release(tmp_path / "nu", NU_CLOCK, seed=6, category=" Human.Pedestrian.Adult")
    out = tmp_path / "interim"
    assert ingest("nuscenes", w.root, out, capsys)[0] == 0
    q = quarantine(out)
    q = q[q["severity"] == "defect"]
    assert len(q) == 0
    a = read_interim(out)["agents"]
    assert out_counts(out) == CLEAN_NU and set(a.loc[a["instance"] != "ego", "cls"]) == {"ped"}
    rows = quarantine(out).query("field == 'name'")
    assert rows["reason"].tolist() == ["normalised name: ' Human.Pedestrian.Adult' read as "
                                       "'human.pedestrian.adult' (white space / case) in 288 annotation(s)"]


# ---- 6. encodings ---------------------------------------------------------------------------------
def test_utf8_byte_order_mark_is_ignored(eu, nu, tmp_path, capsys):
    """nuScenes: 'does not start with [' before; ETH/UCY: 'not numbers'."""
    eth = _eth(tmp_path / "eth")
    for f in (eu.root / "train.json", nu.root / "v1.0-trainval" / "sample_annotation.json",
              nu.root / "v1.0-trainval" / "category.json", eth / "zara1" / "train" / "a.txt"):
        f.write_bytes(b"\xef\xbb\xbf" + f.read_bytes())
    for ds, root, clean in (("europvi", eu.root, CLEAN_EU), ("nuscenes", nu.root, CLEAN_NU),
                            ("ethucy", eth, (2, 2, 40))):
        out = tmp_path / f"o_{ds}"
        assert ingest(ds, root, out, capsys)[0] == 0 and out_counts(out) == clean


def test_utf16_file_is_a_clear_error(eu, nu, tmp_path, capsys):
    """Euro-PVI: read without a word before; nuScenes: 'does not start with ['; ETH: 'not a text file'."""
    eth = _eth(tmp_path / "eth")
    files = {"europvi": (eu.root, eu.root / "train.json"),
             "nuscenes": (nu.root, nu.root / "v1.0-trainval" / "sample.json"),
             "ethucy": (eth, eth / "zara1" / "train" / "b.txt")}
    for ds, (root, f) in files.items():
        f.write_bytes(f.read_text().encode("utf-16"))
        rc, err = ingest(ds, root, tmp_path / f"o_{ds}", capsys)
        assert rc == 2 and f"{f}: field '-': UTF-16" in err and "UTF-8" in err and "iconv" in err, err


def test_latin1_bytes_in_an_eth_file_name_the_offset(tmp_path, capsys):
    eth = _eth(tmp_path / "eth")
    f = eth / "zara1" / "train" / "b.txt"
    f.write_bytes(f.read_bytes() + b"# caf\xe9\n")
    rc, err = ingest("ethucy", eth, tmp_path / "out", capsys)
    assert rc == 2 and f"{f}: field 'line 21': not UTF-8 text: invalid byte b'\\xe9' at offset" in err


# ---- 6. identifiers -------------------------------------------------------------------------------
def _retoken(nu_root: Path, new: dict[str, str]) -> None:
    d = nu_root / "v1.0-trainval"
    inst = json.loads((d / "instance.json").read_text())
    ann = json.loads((d / "sample_annotation.json").read_text())
    for r in inst:
        r["token"] = new.get(r["token"], r["token"])
    for r in ann:
        r["instance_token"] = new.get(r["instance_token"], r["instance_token"])
    (d / "instance.json").write_text(json.dumps(inst))
    (d / "sample_annotation.json").write_text(json.dumps(ann))


def test_empty_instance_token_is_dropped_and_named(nu, tmp_path, capsys):
    """It was a track named '' before."""
    _retoken(nu.root, {"scene-0001_i0": " "})
    out = tmp_path / "interim"
    assert ingest("nuscenes", nu.root, out, capsys, params=with_ingest(max_drop_share=0.1))[0] == 0
    q = quarantine(out)
    q = q[q["severity"] == "defect"]
    assert set(q["field"]) == {"instance_token"} and len(q) == 16 and (q["action"] == "dropped_row").all()
    assert q["reason"].iloc[0].startswith("empty token: instance_token is empty or white space")
    assert out_counts(out) == (6, 17, 96)


def test_instance_tokens_differing_only_by_case_and_white_space_are_named(nu, tmp_path, capsys):
    _retoken(nu.root, {"scene-0001_i0": "TOK", "scene-0001_i1": "tok ", "scene-0002_i0": "Tok"})
    out = tmp_path / "interim"
    assert ingest("nuscenes", nu.root, out, capsys)[0] == 0
    q = quarantine(out)
    q = q[q["severity"] == "defect"]
    assert list(zip(q["file"], q["field"], q["record"], q["action"])) == [
        (str(nu.root / "v1.0-trainval" / "instance.json"), "token", "'TOK', 'tok ', 'Tok'", "kept")]
    assert q["reason"].iloc[0].startswith("near-duplicate ids: 3 instance tokens differ only by white space / case")
    assert out_counts(out) == CLEAN_NU


# ---- 6. the file system, read side ----------------------------------------------------------------
def test_folder_where_a_file_is_expected_is_a_read_error(nu, tmp_path, capsys):
    """'error writing <out>: [Errno 21] Is a directory' before."""
    eth = _eth(tmp_path / "eth")
    (eth / "zara1" / "train" / "c.txt").mkdir()
    table = nu.root / "v1.0-trainval" / "sample.json"
    table.unlink()
    table.mkdir()
    for ds, root, path in (("ethucy", eth, eth / "zara1" / "train" / "c.txt"), ("nuscenes", nu.root, table)):
        rc, err = ingest(ds, root, tmp_path / f"o_{ds}", capsys)
        assert rc == 2 and "error writing" not in err
        assert f"{path}: field '-': is a folder, expected a file" in err
    (eth / "zara1" / "train" / "c.txt").rmdir()
    assert ingest("ethucy", eth, tmp_path / "o_ethucy", capsys)[0] == 0
    assert out_counts(tmp_path / "o_ethucy") == (2, 2, 40)


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads any file whatever its mode")
def test_unreadable_file_is_a_read_error(eu, tmp_path, capsys):
    eth = _eth(tmp_path / "eth")
    for ds, root, f in (("europvi", eu.root, eu.root / "train.json"), ("ethucy", eth, eth / "zara1" / "train" / "a.txt")):
        f.chmod(0)
        rc, err = ingest(ds, root, tmp_path / f"o_{ds}", capsys)
        assert rc == 2 and f"{f}: field '-': permission denied" in err


def _sensors(root: Path, seq_idx: str, stamps: list[str]) -> Path:
    """calibration.json and one camera / lidar file per timestamp for one train sequence."""
    d = root / "sensors" / "train" / seq_idx
    (d / "camera").mkdir(parents=True)
    (d / "lidar").mkdir()
    (d / "calibration.json").write_text(json.dumps({
        "camera": {"modality": "camera", "translation": [1.5, 0.0, 1.6], "rotation": [0.5, -0.5, 0.5, -0.5],
                   "intrinsic": [[1000.0, 0.0, 640.0], [0.0, 1000.0, 403.0], [0.0, 0.0, 1.0]],
                   "width": 1280, "height": 806},
        "lidar": {"modality": "lidar", "translation": [0.0, 0.0, 1.8], "rotation": [1.0, 0.0, 0.0, 0.0]}}))
    for t in stamps:
        (d / "camera" / f"{t}.jpg").write_bytes(b"\xff\xd8 jpeg")
        (d / "lidar" / f"{t}.pcd").write_bytes(b"pcd")
    return d


def test_sensor_file_that_is_a_link_loop_or_a_folder_is_named(eu, tmp_path, capsys):
    """A link loop stopped the whole ingest ('error writing <out>'); a folder named <ts>.jpg was a
    sensor file that exists."""
    stamps = load(eu.root, "train")["seq_ts_dict"]["0"][:5]
    d = _sensors(eu.root, "0", stamps)
    loop, folder = d / "camera" / f"{stamps[1]}.jpg", d / "lidar" / f"{stamps[2]}.pcd"
    loop.unlink()
    loop.symlink_to(loop)
    folder.unlink()
    folder.mkdir()
    out = tmp_path / "interim"
    assert ingest("europvi", eu.root, out, capsys)[0] == 0
    q = quarantine(out)
    assert list(zip(q["file"], q["record"], q["action"], q["severity"])) == [
        (str(loop), f"train/0 camera {stamps[1]}", "kept", "defect"),
        (str(folder), f"train/0 lidar {stamps[2]}", "kept", "defect")]
    assert q["reason"].iloc[0].startswith("unreadable file: symbolic link loop")
    assert q["reason"].iloc[1].startswith("a folder, not a file; record kept with exists = false")
    s = pd.read_parquet(out / "sensors.parquet")
    assert len(s) == 10 and s["exists"].sum() == 8 and out_counts(out) == CLEAN_EU


def test_duplicate_key_in_a_small_nuscenes_table_is_a_defect_row(nu, tmp_path, capsys):
    path = nu.root / "v1.0-trainval" / "category.json"
    path.write_text(path.read_text().replace('"name": ', '"name": "pedestrian", "name": ', 1))
    out = tmp_path / "interim"
    assert ingest("nuscenes", nu.root, out, capsys)[0] == 0
    q = quarantine(out)
    q = q[q["severity"] == "defect"]
    assert list(zip(q["file"], q["field"], q["record"], q["action"])) == [(str(path), "name", "name x2", "kept")]
    assert q["reason"].iloc[0].startswith("duplicate key: 'name' appears 2 times in one JSON object")
    a = read_interim(out)["agents"]
    assert out_counts(out) == CLEAN_NU and set(a.loc[a["instance"] != "ego", "cls"]) == {"ped"}


def test_timestamps_differing_only_by_white_space_are_matched(eu, tmp_path, capsys):
    """A frame 'without annotations' plus an 'unreferenced timestamp' dropped before."""
    doc = load(eu.root, "train")
    a, b = doc["seq_ts_dict"]["0"][5], doc["seq_ts_dict"]["1"][6]
    doc["seq_ts_dict"]["0"][5] = f" {a}"  # padded in the sequence's list
    doc["ts_anno_dict"][f"{b}\n"] = doc["ts_anno_dict"].pop(b)  # padded as the key
    save(eu.root, "train", doc)
    out = tmp_path / "interim"
    assert ingest("europvi", eu.root, out, capsys, strict=True)[0] == 0
    q = quarantine(out)
    assert list(zip(q["field"], q["record"], q["action"], q["severity"])) == [
        ("seq_ts_dict/0", f"train/0 @ ' {a}'", "kept", "info"), ("seq_ts_dict/1", f"train/1 @ '{b}'", "kept", "info")]
    assert q["reason"].iloc[1] == f"white space in a timestamp: '{b}' of seq_ts_dict matched to the ts_anno_dict key '{b}\\n'"
    assert out_counts(out) == CLEAN_EU and len(read_interim(out)["agents"]) == 2000


def test_permission_denied_is_a_read_error_not_a_write_error(eu, tmp_path, capsys, monkeypatch):
    """The same as a mode-0 file, for a run as root (which reads any file): 'error writing <out>:
    [Errno 13]' before."""
    eth = _eth(tmp_path / "eth")
    denied = {eu.root / "train.json", eth / "zara1" / "train" / "a.txt"}
    real = Path.read_bytes

    def read_bytes(self):
        if self in denied:
            raise PermissionError(13, "Permission denied", str(self))
        return real(self)

    monkeypatch.setattr(Path, "read_bytes", read_bytes)
    for ds, root, f in (("europvi", eu.root, eu.root / "train.json"), ("ethucy", eth, eth / "zara1" / "train" / "a.txt")):
        rc, err = ingest(ds, root, tmp_path / f"o_{ds}", capsys)
        assert rc == 2 and "error writing" not in err
        assert f"{f}: field '-': permission denied: the file cannot be read (check its mode and owner)" in err
    denied.clear()
    assert ingest("ethucy", eth, tmp_path / "o_ethucy", capsys)[0] == 0 and out_counts(tmp_path / "o_ethucy") == (2, 2, 40)
