"""Train / val / test splits of the sequences of one dataset (DESIGN.md, "Evaluation protocol").

Output: a table ``sequence, split`` (split in ``train | val | test``), one row per sequence,
sorted by sequence.  Splits are by sequence, so no (sequence, instance) track can be in two splits.

* ``europvi``: ``source_split`` "train" -> train; "valtest" -> val when its ``seq_idx`` (the part of
  the sequence id after the last "/", e.g. "valtest/17" -> "17") is one of the official 100
  validation ids, else test (792/100/185 on the full data, as the official code).
* ``nuscenes``: official train (and ``mini_train``) scenes -> train, except a seeded random subset
  of ``nuscenes_val_fraction`` of them (exact count ``round(fraction * n)``; a permutation of the
  sorted scene names by ``numpy.random.default_rng(seed)``) -> val; official val (``mini_val``)
  -> test, as Trajectron++ did.  "unknown" (a scene outside the official lists) or anything else ->
  an error naming the scenes, unless a split file assigns them (below).
* ``ethucy``: the Social-GAN leave-one-out layout: the folder of the held-out scene ``<test>``
  holds ``<test>/train`` and ``<test>/val`` (the other scenes' files) and ``<test>/test`` (the
  held-out scene).  Those three map to train / val / test; sequences from other scenes' folders
  (which contain the held-out scene's own data) are left out of the table and counted in the
  returned summary, so they never leak into training.

A user's own split file (``split.split_file``: a CSV with columns ``sequence,split`` or a JSON
object ``{sequence: split}``) assigns the sequences it lists, for any dataset; the dataset's rule
splits the others.  Listed sequences that are not in the data are counted in the summary.

Every split must end up non-empty (training selects on val, evaluation uses test): an empty one is
an error naming the setting that emptied it.

This module imports nothing else from ``pvi`` (the split stage depends on this file only).
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

import numpy as np
import pandas as pd

SPLITS = ("train", "val", "test")


def load_val_ids(path: str | Path) -> list[int]:
    """Official Euro-PVI validation ids (``val_seq_ids`` of the JSON file): the one loader of that
    file (the simulator numbers its valtest sequences with it too)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: Euro-PVI validation id file not found (params datasets.europvi.val_ids)")
    try:
        obj = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(obj, dict) or not isinstance(obj.get("val_seq_ids"), list):
        raise ValueError(f"{path}: field 'val_seq_ids' missing or not a list")
    ids = obj["val_seq_ids"]
    if not all(isinstance(i, int) and not isinstance(i, bool) for i in ids):
        raise ValueError(f"{path}: field 'val_seq_ids' must be a list of integers")
    if len(set(ids)) != len(ids):
        raise ValueError(f"{path}: field 'val_seq_ids' has duplicate ids")
    return ids


def _table(seqs: pd.Series, split: np.ndarray) -> pd.DataFrame:
    out = pd.DataFrame({"sequence": pd.array(seqs.astype(str), dtype="string"), "split": pd.array(split, dtype="string")})
    return out.sort_values("sequence", kind="stable").reset_index(drop=True)


def _check(sequences: pd.DataFrame, source: str) -> None:
    for c in ("sequence", "source_split"):
        if c not in sequences.columns:
            raise KeyError(f"{source}: lacks column {c!r}")
        if sequences[c].isna().any():
            raise ValueError(f"{source}: field {c!r} has missing values")
    dup = sequences["sequence"].duplicated()
    if dup.any():
        raise ValueError(f"{source}: field 'sequence' has duplicate ids, e.g. {sequences.loc[dup, 'sequence'].iloc[0]!r}")


def _unknown(sequences: pd.DataFrame, known: set[str], source: str) -> None:
    src = sequences["source_split"].astype(str)
    bad = sorted(set(src) - known)
    if bad:
        names = sorted(sequences.loc[~src.isin(known), "sequence"].astype(str))
        raise ValueError(
            f"{source}: field 'source_split' has values {bad} this dataset's splitter does not know (known: "
            f"{sorted(known)}) for {len(names)} sequence(s): {names[:10]}{' ...' if len(names) > 10 else ''}; "
            f"assign them in your own split file (params split.split_file: a CSV with columns sequence,split)")


def split_europvi(sequences: pd.DataFrame, val_ids: list[int], require_all_val_ids: bool, source: str = "sequences") -> tuple[pd.DataFrame, dict]:
    """Euro-PVI split; ``require_all_val_ids``: error if a val id is not among the valtest sequences."""
    val_ids = [str(i) for i in val_ids]  # compared with the seq_idx part of "valtest/<seq_idx>"
    _check(sequences, source)
    _unknown(sequences, {"train", "valtest"}, source)
    src = sequences["source_split"].astype(str).to_numpy()
    seq_idx = sequences["sequence"].astype(str).str.rsplit("/", n=1).str[-1].to_numpy()
    is_vt = src == "valtest"
    missing = sorted(set(val_ids) - set(seq_idx[is_vt]), key=lambda s: (len(s), s))
    if missing and require_all_val_ids:
        raise ValueError(
            f"{source}: {len(missing)} official validation ids are not valtest sequences (e.g. {missing[:5]}); "
            "set split.europvi_require_all_val_ids: false for a partial dataset"
        )
    is_val = is_vt & np.isin(seq_idx, list(val_ids))
    split = np.where(src == "train", "train", np.where(is_val, "val", "test"))
    return _table(sequences["sequence"], split), {"missing_val_ids": len(missing)}


def split_nuscenes(sequences: pd.DataFrame, val_fraction: float, seed: int, source: str = "sequences") -> tuple[pd.DataFrame, dict]:
    """nuScenes split: official train -> train + seeded val subset, official val -> test."""
    _check(sequences, source)
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"params: split.nuscenes_val_fraction must be in [0, 1), got {val_fraction}")
    train_names, test_names = {"train", "mini_train"}, {"val", "mini_val"}
    _unknown(sequences, train_names | test_names, source)
    src = sequences["source_split"].astype(str).to_numpy()
    names = sequences["sequence"].astype(str).to_numpy()
    train = np.sort(names[np.isin(src, list(train_names))])
    n_val = int(round(val_fraction * len(train)))
    perm = np.random.default_rng(seed).permutation(len(train))
    val = set(train[perm[:n_val]])
    split = np.where(np.isin(src, list(test_names)), "test", np.where(np.isin(names, list(val)), "val", "train"))
    return _table(sequences["sequence"], split), {}


def split_ethucy(sequences: pd.DataFrame, test_scene: str, source: str = "sequences") -> tuple[pd.DataFrame, dict]:
    """ETH/UCY leave-one-out split for the held-out scene ``test_scene`` (see module docstring)."""
    _check(sequences, source)
    src = sequences["source_split"].astype(str)
    scene, sub = src.str.split("/", n=1).str[0].to_numpy(), src.str.split("/", n=1).str[1].to_numpy()
    bad = ~pd.Series(sub).isin(SPLITS).to_numpy()
    if bad.any():
        files = [f"{source}/{s}.txt" for s in sequences["sequence"].astype(str).to_numpy()[bad]]
        raise ValueError(f"{source}: field 'source_split' must be '<scene>/<train|val|test>' for ethucy; "
                         f"{int(bad.sum())} file(s) are not in such a folder: {files[:5]}"
                         f"{' ...' if bad.sum() > 5 else ''}")
    if test_scene not in set(scene):
        raise ValueError(f"{source}: no sequences of held-out scene {test_scene!r} (params split.ethucy_test_scene); scenes: {sorted(set(scene))}")
    keep = scene == test_scene
    table = _table(sequences["sequence"][keep], sub[keep])
    return table, {"left_out_other_scene_folders": int((~keep).sum())}


Splitter = Callable[[pd.DataFrame, dict, str], tuple[pd.DataFrame, dict]]


def _europvi(sequences: pd.DataFrame, params: dict, source: str) -> tuple[pd.DataFrame, dict]:
    ids = load_val_ids(params["datasets"]["europvi"]["val_ids"])
    return split_europvi(sequences, ids, bool(params["split"].get("europvi_require_all_val_ids", True)), source)


def _nuscenes(sequences: pd.DataFrame, params: dict, source: str) -> tuple[pd.DataFrame, dict]:
    return split_nuscenes(sequences, float(params["split"]["nuscenes_val_fraction"]), int(params["seed"]), source)


def _ethucy(sequences: pd.DataFrame, params: dict, source: str) -> tuple[pd.DataFrame, dict]:
    return split_ethucy(sequences, str(params["split"]["ethucy_test_scene"]), source)


SPLITTERS: dict[str, Splitter] = {"europvi": _europvi, "nuscenes": _nuscenes, "ethucy": _ethucy}


EMPTY_HINT = {  # the settings that decide each dataset's val / test split
    "europvi": {"val": "no valtest sequence has an official validation id of datasets.europvi.val_ids",
                "test": "every valtest sequence is an official validation id (datasets.europvi.val_ids)"},
    "nuscenes": {"val": "split.nuscenes_val_fraction of the official train scenes rounds to 0 scenes",
                 "test": "no scene of the official val list (a test set needs official val scenes)"},
    "ethucy": {"val": "the held-out scene has no <scene>/val files", "test": "the held-out scene has no <scene>/test files"},
}


def load_split_file(path: str | Path) -> pd.DataFrame:
    """A user's split file: CSV ``sequence,split`` or JSON ``{sequence: split}`` -> table."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: split file not found (params split.split_file)")
    if path.suffix.lower() == ".json":
        try:
            obj = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}: not valid JSON ({e})") from None
        if not isinstance(obj, dict):
            raise ValueError(f"{path}: expected a JSON object {{sequence: split}}")
        df = pd.DataFrame({"sequence": list(obj), "split": list(obj.values())})
    else:
        try:
            df = pd.read_csv(path, dtype=str, keep_default_na=False)
        except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as e:
            raise ValueError(f"{path}: not a CSV with columns sequence,split ({e})") from None
        missing = [c for c in ("sequence", "split") if c not in df.columns]
        if missing:
            raise ValueError(f"{path}: lacks column(s) {missing} (expected sequence,split)")
    bad = df[~df["split"].isin(SPLITS)]
    if len(bad):
        raise ValueError(f"{path}: field 'split' must be one of {list(SPLITS)}; sequence {bad['sequence'].iloc[0]!r} "
                         f"has {bad['split'].iloc[0]!r}")
    dup = df["sequence"].duplicated()
    if dup.any():
        raise ValueError(f"{path}: field 'sequence' lists {df.loc[dup, 'sequence'].iloc[0]!r} twice")
    return df[["sequence", "split"]].astype(str)


def make_splits(dataset: str, sequences: pd.DataFrame, params: dict, source: str = "sequences") -> tuple[pd.DataFrame, dict]:
    """The split table of ``dataset`` from its sequences table and the params dict; plus a summary."""
    if dataset not in SPLITTERS:
        raise KeyError(f"no splitter for dataset {dataset!r} (known: {sorted(SPLITTERS)})")
    info: dict = {}
    parts = []
    split_file = (params.get("split") or {}).get("split_file")
    rest = sequences
    if split_file:
        own = load_split_file(split_file)
        listed = sequences["sequence"].astype(str).isin(set(own["sequence"]))
        mine = own[own["sequence"].isin(set(sequences["sequence"].astype(str)))]
        parts.append(_table(mine["sequence"], mine["split"].to_numpy()))
        info["split_file"] = {"path": str(split_file), "assigned": int(len(mine)),
                              "listed_not_in_data": int(len(own) - len(mine))}
        rest = sequences[~listed.to_numpy()]
    if len(rest):
        table, more = SPLITTERS[dataset](rest, params, source)
        parts.append(table)
        info.update(more)
    table = pd.concat(parts, ignore_index=True).sort_values("sequence", kind="stable").reset_index(drop=True)
    counts = table["split"].value_counts()
    info["counts"] = {s: int(counts.get(s, 0)) for s in SPLITS}
    empty = [s for s in SPLITS if info["counts"][s] == 0]
    if empty:
        hints = EMPTY_HINT.get(dataset, {})
        raise ValueError(f"{source}: split(s) {empty} would be empty ({info['counts']}): "
                         + "; ".join(f"{s}: {hints.get(s, 'no sequence maps to it')}" for s in empty)
                         + (f"; or assign sequences in split.split_file ({split_file})" if split_file else
                            "; or assign sequences in your own split file (split.split_file)"))
    return table, info
