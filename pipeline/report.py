"""Stage report: the paper's tables, figures and reports/REPORT.md from the MLflow evaluate runs.

    python pipeline/report.py --metrics reports/metrics --stats reports/dataset_stats.json \
        --interim data/interim --processed data/processed --tables reports/tables \
        --figures reports/figures/report --plots reports/plots --report reports/REPORT.md

Params: datasets, seed, protocol, train, runs, scene_runs, visual_runs, visual_datasets, evaluate, transfer, joint,
dose (gains, runs), report.  Reads the per-seed MLflow evaluate / train runs and the per-target parquets beside the metrics
JSONs (the claims' and sanity rows' intervals).  Writes (docs/results.md, README "Report"):
<tables>/results.{md,csv,tex} (every run), table1|table2|table3|table4|appendix_*.{md,tex,csv} (the
paper's layout; markdown cells "ours (paper)"), <tables>/dose_response.{json,md} (the dose-response
experiment, pvi.report.dose), <tables>/claims.json (every verdict, estimate and interval
bound: the regression check's report section), <figures>/*.png (Fig. 2, Fig. 6, qualitative,
training curves, dose_response), <plots>/error_vs_distance.csv and <plots>/training/<dataset>_<run>.csv (dvc plots)
and REPORT.md (data, protocol, the paper's claims checked, protocol gap).
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import pandas as pd

from pvi.params import load_params
from pvi.profiles import PROFILE_DIR, load_profile
from pvi.report import dose as dose_report
from pvi.report import figures as fig
from pvi.report.claims import check_claims, claims_config, claims_record, flagged, nll_rows, sanity
from pvi.report.document import write_report
from pvi.report.intervals import TargetStore
from pvi.report.paper import paper_table, table1, table_keys, write_paper_table, write_table1
from pvi.report.results import (
    aggregate_seeds, collect_budget, collect_experiments, collect_other_protocol, collect_results,
)
from pvi.report.tables import results_table, write_results
from pvi.models.base import PROTOCOLS
from pvi.train.runs import DATA_ERRORS

log = logging.getLogger("report")


def read_stats(path: Path) -> dict | None:
    if not path.exists():
        log.warning("%s not found: Table 1 not written", path)
        return None
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from exc


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--metrics", required=True, type=Path, help="folder of <dataset>/<run>.json and transfer/, joint/")
    ap.add_argument("--stats", required=True, type=Path, help="dataset_stats.json (stats stage)")
    ap.add_argument("--interim", required=True, type=Path, help="folder of data/interim/<dataset> (Fig. 2)")
    ap.add_argument("--processed", required=True, type=Path, help="folder of data/processed/<dataset> (qualitative)")
    ap.add_argument("--tables", required=True, type=Path, help="tables folder")
    ap.add_argument("--figures", required=True, type=Path, help="figures folder")
    ap.add_argument("--plots", required=True, type=Path, help="dvc plots data folder")
    ap.add_argument("--report", required=True, type=Path, help="REPORT.md")
    ap.add_argument("--dose-effects", type=Path, default=None,
                    help="folder of the dose experiment's effect files <dataset>.json "
                         "(default: <metrics>/dose/effect, the dose_effect stages' folder)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        params = load_params()
        datasets = list(params["datasets"])
        visual_runs, visual_datasets = list(params.get("visual_runs") or {}), list(params.get("visual_datasets") or [])
        horizons, n = params["evaluate"]["horizons_s"], max(params["evaluate"]["n_samples"])
        # runs: every dataset; scene_runs (SoPhie with its scene raster): every dataset too
        in_domain = collect_results(args.metrics, list(params["runs"]) + list(params.get("scene_runs") or {}), datasets)
        visual_present = [f"{d}/{r}" for d in visual_datasets for r in visual_runs
                          if (Path(args.metrics) / d / f"{r}.json").exists()]
        if visual_runs and visual_datasets and not visual_present:
            log.warning("no metrics of visual_runs %s on %s: camera/lidar rows are n/a", visual_runs, visual_datasets)
        runs = list(params["runs"]) + list(params.get("scene_runs") or {}) + \
            [r for r in visual_runs if any(p.endswith(f"/{r}") for p in visual_present)]
        if visual_present:  # camera / lidar runs exist on visual_datasets only
            in_domain = pd.concat([in_domain, collect_results(args.metrics, visual_runs, visual_datasets)],
                                  ignore_index=True)
        experiments = collect_experiments(args.metrics)
        per_seed = pd.concat([in_domain, experiments], ignore_index=True) if len(experiments) else in_domain
        long = aggregate_seeds(per_seed)  # one row per evaluation and metric: mean and spread over seeds
        store = TargetStore(per_seed)
        ccfg = claims_config(params)
        checks = sanity(long, store, ccfg)
        marks = {r.group: r.verdict for r in checks if r.group in flagged(checks)}
        in_domain_long = long[long["experiment"] == "in_domain"]
        result_marks = {(r.dataset, r.run): marks[r.group] for r in in_domain_long.drop_duplicates("group").itertuples()
                        if r.group in marks}
        written = write_results(results_table(in_domain_long, runs, horizons, n, result_marks), args.tables, horizons, n)
        stats = read_stats(args.stats)
        if stats is not None:
            written += write_table1(table1(stats), args.tables)
        for key in table_keys():
            written += write_paper_table(paper_table(long, key, marks), key, args.tables)

        cfg = fig.figure_config(params)
        evd = fig.error_vs_distance_data(long, cfg.metric, datasets)
        args.plots.mkdir(parents=True, exist_ok=True)
        evd.to_csv(args.plots / "error_vs_distance.csv", index=False, float_format="%.4f", lineterminator="\n")
        written += [args.plots / "error_vs_distance.csv",
                    fig.plot_error_vs_distance(evd, cfg.metric, args.figures / "error_vs_distance.png", cfg.dpi)]
        curves = fig.training_curves(per_seed, cfg)
        (args.plots / "training").mkdir(parents=True, exist_ok=True)
        for name, data in sorted(curves.items()):
            data.to_csv(args.plots / "training" / f"{name}.csv", index=False, float_format="%.6f", lineterminator="\n")
        written += [args.plots / "training", fig.plot_training_curves(curves, args.figures / "training_curves.png", cfg.dpi)]
        kin = fig.kinematics_examples({ds: args.interim / ds for ds in datasets}, cfg)
        written.append(fig.plot_kinematics(kin, args.figures / "kinematics.png", cfg))
        qual = fig.qualitative_samples(long, {ds: args.processed / ds for ds in datasets}, params, cfg)
        written.append(fig.plot_qualitative(qual, args.figures / "qualitative.png", cfg))

        claims = check_claims(long, store, ccfg)
        other = collect_other_protocol(in_domain, PROTOCOLS)
        budget = collect_budget(per_seed)
        nll = nll_rows(long, store, ccfg, f"nll_{horizons[-1]:g}s")
        record = args.tables / "claims.json"
        record.write_text(json.dumps(claims_record(claims, checks, nll), indent=1, sort_keys=True) + "\n")
        written.append(record)
        effects = args.dose_effects or args.metrics / "dose" / "effect"
        dose = dose_report.dose_response(long, store, ccfg, params, effects)
        dose.figure = dose_report.plot(dose, args.figures / dose_report.FIGURE, cfg.dpi)
        written += [dose.figure, *dose_report.write_tables(dose, args.tables, budget)]
        paper_yaml = PROFILE_DIR / "paper.yaml"
        paper = load_profile("paper") if paper_yaml.exists() else None  # the release schedules (Budget table)
        write_report(args.report, params, stats, claims, long, other, cfg.metric, written, budget, checks, nll, paper,
                     dose=dose)
        for path in [*written, args.report]:
            log.info("wrote %s", path)
        for c in claims:
            log.info("claim %s: %s", c.key, c.line())
    except DATA_ERRORS as exc:  # a data / params / MLflow-state problem: one clear line, no traceback
        log.error("%s", exc)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
