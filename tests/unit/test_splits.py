"""Split rules (pvi.data.splits)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pvi.data import splits as sp

ROOT = Path(__file__).resolve().parents[2]
VAL_IDS = ROOT / "data" / "europvi_val_ids.json"


def europvi_sequences() -> pd.DataFrame:
    """The real id layout: train 0..791; valtest = the 100 val ids plus the 185 smallest other ids."""
    val = sorted(int(i) for i in json.loads(VAL_IDS.read_text())["val_seq_ids"])
    others = [i for i in range(10_000) if i not in set(val)][:185]
    vt = sorted(val + others)
    seqs = [f"train/{i}" for i in range(792)] + [f"valtest/{i}" for i in vt]
    return pd.DataFrame({"sequence": seqs, "source_split": ["train"] * 792 + ["valtest"] * len(vt)})


def test_europvi_counts_792_100_185():
    ids = sp.load_val_ids(VAL_IDS)
    assert len(ids) == 100
    table, info = sp.split_europvi(europvi_sequences(), ids, require_all_val_ids=True)
    counts = table["split"].value_counts().to_dict()
    assert counts == {"train": 792, "val": 100, "test": 185}
    assert info["missing_val_ids"] == 0
    val_idx = set(table.loc[table["split"] == "val", "sequence"].str.split("/").str[1])
    assert val_idx == {str(i) for i in ids}
    # train/<id> with an id that is also a val id stays in train
    assert table.set_index("sequence").loc[f"train/{ids[0]}", "split"] == "train"


def test_no_track_in_two_splits():
    seqs = europvi_sequences()
    table, _ = sp.split_europvi(seqs, sp.load_val_ids(VAL_IDS), True)
    assert table["sequence"].is_unique and len(table) == len(seqs)
    # tracks (sequence, instance): give every sequence the same instance ids
    tracks = pd.DataFrame({"sequence": np.repeat(seqs["sequence"], 3).to_numpy(), "instance": ["ego", "1", "2"] * len(seqs)})
    tracks = tracks.merge(table, on="sequence")
    n_splits = tracks.groupby(["sequence", "instance"])["split"].nunique()
    assert (n_splits == 1).all()


def test_europvi_missing_val_ids():
    seqs = europvi_sequences()
    ids = sp.load_val_ids(VAL_IDS)
    partial = seqs[~seqs["sequence"].eq(f"valtest/{ids[3]}")]
    with pytest.raises(ValueError, match="validation ids are not valtest sequences"):
        sp.split_europvi(partial, ids, require_all_val_ids=True)
    table, info = sp.split_europvi(partial, ids, require_all_val_ids=False)
    assert info["missing_val_ids"] == 1
    assert table["split"].value_counts().to_dict() == {"train": 792, "val": 99, "test": 185}
    bad = seqs.copy()
    bad.loc[0, "source_split"] = "holdout"
    with pytest.raises(ValueError, match="'source_split' has values \\['holdout'\\]"):
        sp.split_europvi(bad, ids, True)


def test_val_id_file_errors(tmp_path: Path):
    with pytest.raises(FileNotFoundError, match="nope.json"):
        sp.load_val_ids(tmp_path / "nope.json")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(ValueError, match="bad.json: not valid JSON"):
        sp.load_val_ids(tmp_path / "bad.json")
    (tmp_path / "nokey.json").write_text('{"ids": [1]}')
    with pytest.raises(ValueError, match="'val_seq_ids'"):
        sp.load_val_ids(tmp_path / "nokey.json")


def nuscenes_sequences(n_train=700, n_val=150) -> pd.DataFrame:
    names = [f"scene-{i:04d}" for i in range(n_train + n_val)]
    return pd.DataFrame({"sequence": names, "source_split": ["train"] * n_train + ["val"] * n_val})


def test_nuscenes_seeded_val_subset():
    seqs = nuscenes_sequences()
    a, _ = sp.split_nuscenes(seqs, 0.15, seed=1)
    b, _ = sp.split_nuscenes(seqs.iloc[::-1], 0.15, seed=1)  # row order does not matter
    c, _ = sp.split_nuscenes(seqs, 0.15, seed=2)
    pd.testing.assert_frame_equal(a, b)
    assert a["split"].value_counts().to_dict() == {"train": 595, "val": 105, "test": 150}
    assert not a["split"].equals(c["split"])
    official_val = set(seqs.loc[seqs["source_split"] == "val", "sequence"])
    assert set(a.loc[a["split"] == "test", "sequence"]) == official_val
    mini = pd.DataFrame({"sequence": ["s1", "s2", "s3"], "source_split": ["mini_train", "mini_train", "mini_val"]})
    m, _ = sp.split_nuscenes(mini, 0.5, seed=0)
    assert m["split"].value_counts().to_dict() == {"train": 1, "val": 1, "test": 1}
    unk = mini.assign(source_split=["unknown", "train", "val"])
    with pytest.raises(ValueError, match="unknown"):
        sp.split_nuscenes(unk, 0.15, 0)


def test_ethucy_leave_one_out():
    seqs = pd.DataFrame({
        "sequence": ["eth/train/hotel", "eth/val/hotel", "eth/test/eth", "hotel/train/eth", "hotel/test/hotel"],
        "source_split": ["eth/train", "eth/val", "eth/test", "hotel/train", "hotel/test"],
    })  # fmt: skip
    t, info = sp.split_ethucy(seqs, "eth")
    assert dict(zip(t["sequence"], t["split"])) == {"eth/test/eth": "test", "eth/train/hotel": "train", "eth/val/hotel": "val"}
    assert info["left_out_other_scene_folders"] == 2
    with pytest.raises(ValueError, match="held-out scene 'zara1'"):
        sp.split_ethucy(seqs, "zara1")


def test_make_splits_registry_and_stage(tmp_path: Path, monkeypatch):
    params = {"seed": 3, "split": {"nuscenes_val_fraction": 0.2}, "datasets": {}}
    table, info = sp.make_splits("nuscenes", nuscenes_sequences(10, 5), params)
    assert info["counts"] == {"train": 8, "val": 2, "test": 5}
    with pytest.raises(KeyError, match="no splitter"):
        sp.make_splits("lyft", nuscenes_sequences(), params)

    import sys

    sys.path.insert(0, str(ROOT / "pipeline"))
    import split as stage  # pipeline/split.py

    interim = tmp_path / "interim"
    interim.mkdir()
    nuscenes_sequences(10, 5).to_parquet(interim / "sequences.parquet")
    (tmp_path / "params.yaml").write_text("seed: 3\nsplit: {nuscenes_val_fraction: 0.2}\ndatasets: {}\n")
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "p" / "splits.parquet"
    assert stage.main(["--dataset", "nuscenes", "--interim", str(interim), "--out", str(out)]) == 0
    pd.testing.assert_frame_equal(pd.read_parquet(out), table)
    assert stage.main(["--dataset", "nuscenes", "--interim", str(tmp_path / "none"), "--out", str(out)]) == 1
