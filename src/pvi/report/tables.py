"""Tables as Markdown, CSV and LaTeX (booktabs), written deterministically.

* ``results``: rows = runs (params order), columns = ADE and FDE at each horizon for Best-of-N
  (the largest N of ``evaluate.n_samples``) per dataset, as in the paper's Tables 2 and 3 (which
  report FDE; ADE is in its appendix): the mean over seeds, in Markdown with its standard
  deviation (``mean±sd``; the CSV has ``sd:<column>``).  A learned run that does not beat sampled
  constant velocity with the report's interval (``pvi.report.claims.sanity``) is marked
  ``SANITY_MARK`` on its dataset's cells (and the CSV's ``sanity:<dataset>`` says why).
* ``STATS_FIELDS``: where the paper's Table 1 columns are in ``reports/dataset_stats.json``
  (the table itself: ``pvi.report.paper.table1``); a field not found is shown as ``n/a``.
"""
from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any, Sequence

import pandas as pd

log = logging.getLogger(__name__)

DECIMALS = 2  # the paper's tables print metres to two decimals
MISSING = "n/a"
SANITY_MARK = "†"
SANITY_NOTE = (f"{SANITY_MARK} = does not beat sampled constant velocity (cv_sampled) on the same test targets "
               "with the 95 % interval (REPORT.md, \"Sanity\").")
METRICS = ("ade", "fde")
LEAD = ["run", "method", "pp", "pv"]  # the first columns of the results table

# Table 1 column -> key of a dataset's entry in dataset_stats.json (pvi.data.stats.table1_row; "a.b" = nested).
# Camera / Lidar: whether sensor files exist on disk (not only rows naming them).
STATS_FIELDS: dict[str, str] = {
    "Scenes": "table1.sequences",
    "Length (h)": "table1.hours",
    "Pedestrians": "table1.ped_tracks",
    "Bicyclists": "table1.bike_tracks",
    "Camera": "table1.sensors.camera.files",
    "Lidar": "table1.sensors.lidar.files",
    "Data": "data",
}


def metric_name(metric: str, horizon_s: float, n: int) -> str:
    return f"test/{metric}_{horizon_s:g}s_n{n}"


def results_table(long: pd.DataFrame, runs: Sequence[str], horizons_s: Sequence[float], n: int,
                  flags: dict[tuple[str, str], str] | None = None) -> pd.DataFrame:
    """Wide table: one row per run; columns run, method, pp, pv, then ``<dataset>/<metric>_<h>s_n<N>``
    (mean over seeds), then ``sd:<dataset>/<metric>_<h>s_n<N>`` (spread over seeds) and
    ``sanity:<dataset>`` (``flags``: (dataset, run) -> sanity verdict of rows that do not beat
    sampled constant velocity; empty otherwise).  ``long``: the seed-aggregated in-domain table."""
    datasets = sorted(long["dataset"].unique())
    meta = long.drop_duplicates("run").set_index("run")
    values = long.set_index(["dataset", "run", "metric"])
    flags = flags or {}
    rows = []
    for run in runs:
        row: dict[str, Any] = {"run": run, "method": meta.at[run, "method"], "pp": meta.at[run, "pp"],
                               "pv": meta.at[run, "pv"]}
        spread: dict[str, Any] = {}
        for ds in datasets:
            for m in METRICS:
                for h in horizons_s:
                    key = metric_name(m, h, n)
                    col = f"{ds}/{key.removeprefix('test/')}"
                    found = (ds, run, key) in values.index
                    row[col] = float(values.at[(ds, run, key), "value"]) if found else math.nan
                    spread[f"sd:{col}"] = float(values.at[(ds, run, key), "spread"]) if found else math.nan
        spread.update({f"sanity:{ds}": flags.get((ds, run), "") for ds in datasets})
        rows.append({**row, **spread})
    return pd.DataFrame(rows)


def value_columns(wide: pd.DataFrame) -> list[str]:
    """The metric columns of a results table (not the lead, spread or sanity columns)."""
    return [c for c in wide.columns if c not in LEAD and ":" not in c]


def column_label(column: str) -> str:
    """``europvi/ade_1s_n20`` -> ``europvi ADE 1s``."""
    dataset, name = column.split("/", 1)
    metric, horizon, _ = name.split("_")
    return f"{dataset} {metric.upper()} {horizon}"


def _fmt(value: Any) -> str:
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return MISSING if math.isnan(value) else f"{value:.{DECIMALS}f}"
    if value is None:
        return MISSING
    return str(value)


def fmt_mean_sd(mean: float, sd: float) -> str:
    """``0.62±0.03`` (the spread over seeds), ``0.62`` with one seed, ``n/a`` without a value."""
    if math.isnan(mean):
        return MISSING
    return _fmt(mean) if math.isnan(sd) else f"{_fmt(mean)}±{sd:.{DECIMALS}f}"


def to_markdown(df: pd.DataFrame, header: Sequence[str] | None = None) -> str:
    header = list(header or df.columns)
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(_fmt(v) for v in row) + " |" for row in df.itertuples(index=False)]
    return "\n".join(lines) + "\n"


def _tex_escape(text: str) -> str:
    return (text.replace("\\", r"\textbackslash{}").replace("_", r"\_").replace("&", r"\&").replace("%", r"\%")
            .replace(SANITY_MARK, r"$^\dagger$"))


def results_to_latex(wide: pd.DataFrame, horizons_s: Sequence[float], n: int) -> str:
    """booktabs tabular: a header row per dataset spanning its ADE/FDE columns (means over seeds;
    a flagged dataset's cells carry the sanity mark)."""
    lead = LEAD
    data_cols = value_columns(wide)
    datasets = list(dict.fromkeys(c.split("/", 1)[0] for c in data_cols))
    per_ds = len(data_cols) // max(len(datasets), 1)
    lines = [r"\begin{tabular}{l" + "c" * (len(lead) - 1 + len(data_cols)) + "}", r"\toprule"]
    spans = " & ".join(rf"\multicolumn{{{per_ds}}}{{c}}{{{_tex_escape(ds)} (Best of $N\!=\!{n}$)}}" for ds in datasets)
    lines.append(" & " * (len(lead) - 1) + " & " + spans + r" \\")
    sub = [f"{m.upper()} $t+{h:g}$ s" for _ in datasets for m in METRICS for h in horizons_s]
    lines.append(" & ".join(["Run", "Method", "P-P", "P-V", *sub]) + r" \\")
    lines.append(r"\midrule")
    for row in wide.to_dict("records"):
        cells = [_fmt(row[c]) for c in lead] + [_fmt(row[c]) + _mark(row, c) for c in data_cols]
        lines.append(" & ".join(_tex_escape(v) for v in cells) + r" \\")
    lines += [r"\bottomrule", r"\end{tabular}"]
    return "\n".join(lines) + "\n"


def _mark(row: dict[str, Any], column: str) -> str:
    return f" {SANITY_MARK}" if row.get(f"sanity:{column.split('/', 1)[0]}") else ""


def write_results(wide: pd.DataFrame, out_dir: str | Path, horizons_s: Sequence[float], n: int) -> list[Path]:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    cols = value_columns(wide)
    header = ["Run", "Method", "P-P", "P-V"] + [column_label(c) for c in cols]
    body = wide[LEAD].copy()
    for c in cols:
        body[c] = [fmt_mean_sd(v, sd) + _mark(row, c) for v, sd, row in zip(wide[c], wide[f"sd:{c}"], wide.to_dict("records"))]
    paths = [out_dir / f"results.{ext}" for ext in ("md", "csv", "tex")]
    note = (f"Best of N={n} ADE / FDE (m) on the test split at t+{', '.join(f'{h:g}' for h in horizons_s)} s, "
            f"mean±sd over seeds; read from the MLflow evaluate runs. {SANITY_NOTE}\n\n")
    paths[0].write_text(note + to_markdown(body, header))
    wide.to_csv(paths[1], index=False, float_format="%.4f", lineterminator="\n")
    paths[2].write_text(results_to_latex(wide, horizons_s, n))
    return paths


def _lookup(entry: dict[str, Any], dotted: str) -> Any:
    node: Any = entry
    for key in dotted.split("."):
        if not isinstance(node, dict) or key not in node:
            return None
        node = node[key]
    return node
