"""The paper's tables (2, 3, 4 and the appendix tables) in its row and column layout, our numbers
beside the published ones.

The layout and the published numbers are data: ``paper_numbers.json`` (transcribed by hand from
the paper's LaTeX).  Each table names its ``source`` (the MLflow evaluate runs it reads: tag
``experiment``; in-domain tables also the dataset) and its rows select runs by tags (``method``,
``pp``, ``pv``, ``visual``, maybe ``train_dataset``), never by run key, so the tables work for
whatever runs exist: a row without a run shows ``n/a``.  Runs of a source that no paper row
selects are appended below the paper's rows of the tables with ``extra_runs`` (Tables 2 and 3;
label = run key, or an ablation's label (``ablations``), paper numbers ``n/a``).  An ablation run
shares a paper row's tags but is never selected by them (``select_run``).

Written per table: ``<key>.md`` (cells ``ours (paper)``), ``<key>.tex`` (booktabs, ours only,
the paper's column groups) and ``<key>.csv`` (ours and ``paper:<column>``).
"""
from __future__ import annotations

import json
import logging
import math
from functools import lru_cache
from pathlib import Path
from typing import Any, Mapping

import pandas as pd

from pvi.report.tables import MISSING, SANITY_MARK, SANITY_NOTE, _fmt, _tex_escape, fmt_mean_sd, to_markdown

log = logging.getLogger(__name__)

PAPER_FILE = Path(__file__).with_name("paper_numbers.json")
METRIC_PREFIX = "test/"
CHECK = {"true": "yes", "false": "--"}  # the paper's check mark / dash of the P-P, P-V columns


@lru_cache(maxsize=1)
def paper_numbers() -> dict[str, Any]:
    return json.loads(PAPER_FILE.read_text())


def ablations() -> dict[str, str]:
    """Run key -> table label of our ablation runs (``paper_numbers.json`` ``ablations``): runs whose
    tags equal a paper row's (e.g. ``jbcvae_pppv_egoctx``: Joint-beta-cVAE P-P+P-V without the ego's
    future as a loss target) although the paper has no such run.  ``select_run`` never returns
    them for a selection by tags, so no paper row, claim or figure takes one by accident."""
    return {k: v for k, v in paper_numbers().get("ablations", {}).items() if not k.startswith("_")}


def table_keys() -> list[str]:
    return list(paper_numbers()["tables"])


def source_runs(long: pd.DataFrame, source: Mapping[str, str]) -> pd.DataFrame:
    """One row per evaluation (``group``) of ``long`` (the results long table) that matches
    ``source`` (``experiment`` and optionally ``dataset``), in the order of ``long``."""
    runs = long.drop_duplicates("group")
    keep = runs["experiment"] == source["experiment"]
    if "dataset" in source:
        keep &= runs["dataset"] == source["dataset"]
    return runs[keep]


def select_run(runs: pd.DataFrame, select: Mapping[str, str], what: str = "") -> str | None:
    """The ``group`` (one evaluation, all its seeds) of the first run whose tags match ``select``
    (None: no such run); an ablation run (``ablations``) only when ``select`` names its ``run``."""
    keep = pd.Series(True, index=runs.index)
    if "run" not in select and "run" in runs.columns:
        keep &= ~runs["run"].isin(list(ablations()))
    for tag, value in select.items():
        keep &= runs[tag].astype(str) == str(value)
    ids = list(dict.fromkeys(runs.loc[keep, "group"]))
    if len(ids) > 1:
        log.warning("%s: %d runs match %s; using run %s", what, len(ids), dict(select), runs.loc[keep, "run"].iloc[0])
    return ids[0] if ids else None


def metric_values(long: pd.DataFrame, group: str | None, columns: list[str], field: str = "value") -> list[float]:
    """``test/<column>`` of evaluation ``group`` for each column (NaN where missing): the mean over
    seeds (``field`` "value") or their spread ("spread")."""
    if group is None:
        return [math.nan] * len(columns)
    values = long[long["group"] == group].set_index("metric")[field]
    return [float(values.get(METRIC_PREFIX + c, math.nan)) for c in columns]


def columns_of(spec: Mapping[str, Any]) -> list[str]:
    return [c for _, cols in spec["groups"] for c in cols]


def paper_table(long: pd.DataFrame, key: str, flags: Mapping[str, str] | None = None) -> pd.DataFrame:
    """Table ``key`` of paper_numbers.json from the seed-aggregated long table: columns label, run,
    ``sanity`` (``flags``: group -> the sanity verdict of rows that do not beat sampled constant
    velocity; the label then ends in ``SANITY_MARK``), the lead columns, then per metric column ours
    (``<column>``: mean over seeds), its spread over seeds (``sd:<column>``) and the paper's
    (``paper:<column>``)."""
    spec = paper_numbers()["tables"][key]
    cols = columns_of(spec)
    runs = source_runs(long, spec["source"])
    flags = flags or {}
    used: set[str] = set()
    rows = []
    for row in spec["rows"]:
        group = select_run(runs, row["select"], f"{key} row {row['label']}")
        if group is not None:
            used.add(group)
        rows.append(_row(long, runs, spec, row["label"], row, group, cols, row["paper"], flags))
    for r in runs.itertuples(index=False) if spec.get("extra_runs") else ():  # our runs that are not a paper row
        if r.group not in used:
            sel = {"pp": r.pp, "pv": r.pv}
            label = ablations().get(r.run, f"{r.run} (not in paper)")
            rows.append(_row(long, runs, spec, label, {"select": sel}, r.group, cols,
                             [math.nan] * len(cols), flags))
    return pd.DataFrame(rows)


def _row(long: pd.DataFrame, runs: pd.DataFrame, spec: Mapping[str, Any], label: str, row: Mapping[str, Any],
         group: str | None, cols: list[str], paper: list[float], flags: Mapping[str, str]) -> dict[str, Any]:
    flag = flags.get(group, "") if group is not None else ""
    out: dict[str, Any] = {"label": label + (f" {SANITY_MARK}" if flag else "")}
    out["run"] = runs.loc[runs["group"] == group, "run"].iloc[0] if group is not None else MISSING
    out["sanity"] = flag
    lead = row.get("lead") or [CHECK.get(str(row["select"].get(t, "")), MISSING) for t in ("pp", "pv")]
    for name, value in zip(spec["lead"], lead):
        out[name] = value
    for c, ours, sd, pub in zip(cols, metric_values(long, group, cols), metric_values(long, group, cols, "spread"), paper):
        out[c] = ours
        out[f"sd:{c}"] = sd
        out[f"paper:{c}"] = float(pub) if pub is not None else math.nan
    return out


def _pair(ours: float, sd: float, paper: float) -> str:
    return f"{fmt_mean_sd(ours, sd)} ({_fmt(paper)})"


def to_markdown_pairs(table: pd.DataFrame, key: str) -> str:
    spec = paper_numbers()["tables"][key]
    cols = columns_of(spec)
    header = ["Method", "Run", *spec["lead"]] + [f"{g} {c.split('_')[1]}" for g, cs in spec["groups"] for c in cs]
    body = table[["label", "run", *spec["lead"]]].copy()
    for c in cols:
        body[c] = [_pair(o, d, p) for o, d, p in zip(table[c], table[f"sd:{c}"], table[f"paper:{c}"])]
    return to_markdown(body, header)


def to_latex(table: pd.DataFrame, key: str) -> str:
    """booktabs tabular in the paper's layout (our numbers)."""
    spec = paper_numbers()["tables"][key]
    lead, groups = spec["lead"], spec["groups"]
    n_lead = 1 + len(lead)
    lines = [r"\begin{tabular}{l" + "c" * (len(lead) + len(columns_of(spec))) + "}", r"\toprule"]
    spans = [rf"\multicolumn{{{len(cs)}}}{{c}}{{{_tex_escape(g)}}}" for g, cs in groups]
    lines.append(" & " * (n_lead - 1) + " & " + " & ".join(spans) + r" \\")
    sub = [f"$t+{c.split('_')[1].removesuffix('s')}$ s" for _, cs in groups for c in cs]
    lines.append(" & ".join(["Method", *(_tex_escape(x) for x in lead), *sub]) + r" \\")
    lines.append(r"\midrule")
    for r in table.to_dict("records"):
        cells = [r["label"], *(r[x] for x in lead), *(r[c] for c in columns_of(spec))]
        lines.append(" & ".join(_tex_escape(_fmt(v)) for v in cells) + r" \\")
    lines += [r"\bottomrule", r"\end{tabular}"]
    return "\n".join(lines) + "\n"


def write_paper_table(table: pd.DataFrame, key: str, out_dir: str | Path) -> list[Path]:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    spec = paper_numbers()["tables"][key]
    md, tex, csv = (out_dir / f"{key}.{ext}" for ext in ("md", "tex", "csv"))
    md.write_text(f"{spec['title']}. Cells: ours, mean ± standard deviation over seeds (paper); n/a = no such run; "
                  f"{SANITY_NOTE}\n\n" + to_markdown_pairs(table, key))
    tex.write_text(to_latex(table, key))
    table.to_csv(csv, index=False, float_format="%.4f", lineterminator="\n")
    return [md, tex, csv]


def table1(stats: Mapping[str, Any]) -> pd.DataFrame:
    """Table 1 in the paper's columns, one row per dataset: ours and ``paper:<column>`` beside.

    Ours: from dataset_stats.json (scenes = sequences, hours, ped / bike tracks, camera and lidar
    files); Location, Seg. Maps and IMU are not measured (``n/a``).
    """
    from pvi.report.tables import STATS_FIELDS, _lookup

    spec = paper_numbers()["table1"]
    rows = []
    for ds in sorted(k for k, v in stats.items() if isinstance(v, dict)):
        row: dict[str, Any] = {"Dataset": ds}
        paper = dict(zip(spec["columns"], spec["rows"].get(ds, [None] * len(spec["columns"]))))
        for col in spec["columns"]:
            field = STATS_FIELDS.get({"Front Camera": "Camera"}.get(col, col))
            row[col] = _lookup(stats[ds], field) if field else None
            if field and row[col] is None:
                log.warning("dataset_stats.json: %s lacks field %s; shown as %s", ds, field, MISSING)
            row[f"paper:{col}"] = paper[col]
        row["Data"] = stats[ds].get("data")
        rows.append(row)
    return pd.DataFrame(rows)


def write_table1(table: pd.DataFrame, out_dir: str | Path) -> list[Path]:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    cols = paper_numbers()["table1"]["columns"]
    body = table[["Dataset"]].copy()
    for c in cols:
        body[c] = [f"{_fmt(o)} ({_fmt(p)})" for o, p in zip(table[c], table[f"paper:{c}"])]
    body["Data"] = table["Data"]
    md, tex, csv = (out_dir / f"table1.{ext}" for ext in ("md", "tex", "csv"))
    md.write_text("Table 1: dataset statistics. Cells: ours (paper); Location, Seg. Maps, IMU are not measured.\n\n"
                  + to_markdown(body))
    lines = [r"\begin{tabular}{l" + "c" * (len(cols) + 1) + "}", r"\toprule",
             " & ".join(["Dataset", *cols, "Data"]) + r" \\", r"\midrule"]
    for r in table.to_dict("records"):
        lines.append(" & ".join(_tex_escape(_fmt(r[c])) for c in ["Dataset", *cols, "Data"]) + r" \\")
    tex.write_text("\n".join([*lines, r"\bottomrule", r"\end{tabular}"]) + "\n")
    table.to_csv(csv, index=False, lineterminator="\n")
    return [md, tex, csv]
