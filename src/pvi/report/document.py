"""``reports/REPORT.md``.

Its first screen says everything needed to judge a verdict without opening another file: the data
source (simulated / real), the protocol, the training budget (steps, and which runs stopped on the
validation plateau and which ran out of steps), the seeds, how the intervals are made, and every
claim's verdict with its interval; then the sanity rows (each learned run against sampled constant
velocity).  Below: the training budget per run, the data, the protocol, each claim's comparisons,
the leak_free vs paper protocol gap, and the list of outputs (docs/results.md explains how to read it).
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Iterator, Mapping, Sequence

import pandas as pd

from pvi.models.registry import HYPERPARAMETER_RULE, RELEASED_LR
from pvi.report.claims import BASELINES, BEATS, PV_CLAIM, Claim, NllRow, Sanity
from pvi.report.dose import DoseResult, dose_section
from pvi.report.paper import METRIC_PREFIX
from pvi.report.results import IN_DOMAIN, aggregate_seeds
from pvi.report.tables import SANITY_MARK

PROTOCOL_HOWTO = ("`dvc exp run -S protocol=paper` re-runs train + evaluate of every run under the paper "
                  "protocol (the data stages do not depend on `protocol`, so they are not re-run); the MLflow "
                  "runs it logs are tagged `protocol=paper` and the next report (under either protocol) "
                  "finds them by tags and fills this section. `git checkout params.yaml dvc.lock && dvc checkout` "
                  "returns to leak_free.")
MAX_LISTED = 12  # runs named in a first-screen line before "and k more"


def _data_sources(params: Mapping[str, Any]) -> str:
    parts = []
    for ds, spec in (params.get("datasets") or {}).items():
        src = spec.get("source", "?")
        parts.append(f"{ds}: **{'SIMULATED' if src == 'simulated' else 'real'}**"
                     + ("" if src == "simulated" else f" (`{spec.get('raw')}`)"))
    return "; ".join(parts)


def _listed(items: Sequence[str]) -> str:
    shown = ", ".join(items[:MAX_LISTED])
    return shown + (f" and {len(items) - MAX_LISTED} more" if len(items) > MAX_LISTED else "")


def learned(budget: pd.DataFrame) -> pd.Series:
    """Which train runs are learned seeds (``max_steps`` > 0); the parameter-free baselines are not."""
    if "max_steps" not in budget:
        return pd.Series(False, index=budget.index)
    return budget["max_steps"].fillna(0) > 0


def distinct_trainings(trained: pd.DataFrame) -> pd.DataFrame:
    """One row per training: an evaluation that re-uses another's trained model (the transfer and
    joint experiments evaluate in-domain trainings on other windows) shares its ``train_run_id``
    and is counted once; rows without a known train run count per (evaluation, seed)."""
    if not {"train_run_id", "group", "seed"} <= set(trained.columns):
        return trained
    known = ~trained["train_run_id"].fillna("").isin(["", "unknown"])
    key = trained["train_run_id"].where(known, trained["group"] + "#" + trained["seed"].astype(str))
    return trained.loc[~key.duplicated()]


def budget_line(params: Mapping[str, Any], budget: pd.DataFrame) -> str:
    t = params["train"]
    rule = (f"stop on the validation plateau (the best val FDE improved by <= {100 * t['plateau_min_rel_improvement']:g} % "
            f"over the last {t['plateau_patience']} validations)" if t.get("plateau_patience") else "no early stopping")
    head = (f"at most {t['max_steps']} optimiser steps of {t['batch_size']} windows, validation every "
            f"{t['val_every_steps']} steps, {rule}")
    trained = distinct_trainings(budget[learned(budget)])
    if trained.empty:
        return head + "; no trained run found."
    plateaued = trained[trained["plateaued"] == True]  # noqa: E712 (None = not logged)
    not_plateaued = trained[trained["plateaued"] != True]  # noqa: E712
    line = (f"{head}. **{len(plateaued)} of {len(trained)}** distinct trainings (seeds) stopped on the plateau "
            f"(steps: median {trained['steps'].median():.0f}, max {trained['steps'].max():.0f})")
    if len(not_plateaued):
        names = [f"{r.group.split(':', 1)[1]} seed {r.seed} ({r.steps:.0f} steps{_last_improvement(r)})"
                 for r in not_plateaued.itertuples()]
        line += f"; **NOT plateaued (budget ran out): {_listed(names)}** -- their numbers may still improve with more steps"
    return line + "."


def _last_improvement(r: Any) -> str:
    step = getattr(r, "selected_step", math.nan)
    return f", last improvement at {step:.0f}" if isinstance(step, (int, float)) and math.isfinite(step) else ""


def training_evidence(group: str, budget: pd.DataFrame) -> str:
    """One line on how a run's seeds trained: plateaued or not, and the step of each seed's kept
    weights (its last validation improvement) against its steps -- why a number may be what it is."""
    g = distinct_trainings(budget[(budget["group"] == group) & learned(budget)])
    if g.empty:
        return "--"
    plat = int((g["plateaued"] == True).sum())  # noqa: E712
    best = "/".join(f"{s:.0f}" if math.isfinite(s) else "?" for s in g.get("selected_step", pd.Series([math.nan] * len(g))))
    steps = "/".join(f"{s:.0f}" for s in g["steps"])
    return f"plateaued {plat} of {len(g)}; best validation at step {best} of {steps}"


def _learned_specs(params: Mapping[str, Any]) -> Iterator[tuple[str, Mapping[str, Any]]]:
    """(run key, spec) of every run of params ``runs`` / ``scene_runs`` / ``visual_runs`` whose method
    has a released lr (the learned methods of ``pvi.models.registry.RELEASED_LR``)."""
    for section in ("runs", "scene_runs", "visual_runs"):
        for name, spec in (params.get(section) or {}).items():
            if spec.get("method") in RELEASED_LR:
                yield name, spec


def hyperparameter_line(params: Mapping[str, Any]) -> str:
    """Whether every learned run of the params trains at its method's released lr (the rule of
    ``pvi.models.registry``), naming the runs that do not."""
    default = (params.get("train") or {}).get("lr")
    off = []
    for name, spec in _learned_specs(params):
        released = RELEASED_LR[spec["method"]][0]
        lr = (spec.get("train") or {}).get("lr", default)
        if lr is None or float(lr) != released:
            off.append(f"{name} {lr:g} (released {released:g})" if lr is not None else f"{name} ?")
    line = (f"one rule for every method: {HYPERPARAMETER_RULE}" if not off else
            f"**not one rule**: {_listed(off)} train off their method's released lr -- compare those methods "
            f"with care (the rule: {HYPERPARAMETER_RULE})")
    return line + "; " + schedule_line(params)


def schedule_line(params: Mapping[str, Any]) -> str:
    """The lr schedule of the learned runs (``train.lr_schedule``), naming runs that override it."""
    t = params.get("train") or {}
    kind = t.get("lr_schedule", "release")
    text = (f"lr schedule `cosine` for every optimiser: {t.get('lr_warmup_steps', 0)} warm-up steps, then down to "
            f"{t.get('lr_final_fraction', 1.0):g} x lr at the last step" if kind == "cosine"
            else f"lr schedule `{kind}`: each method's release schedule")
    own = [f"{name} ({spec['train']['lr_schedule']})" for name, spec in _learned_specs(params)
           if (spec.get("train") or {}).get("lr_schedule", kind) != kind]
    return text + (f"; **other schedule**: {_listed(own)}" if own else "")


def code_line(budget: pd.DataFrame) -> str:
    """The git commit(s) of the code that trained the runs (their train runs' ``git_commit`` tags):
    every train run counts, the learned seeds (``max_steps`` > 0, as in the Budget row) and the
    parameter-free baselines, and each commit says how many of its runs are learned seeds."""
    known = distinct_trainings(budget[budget["git_commit"].fillna("") != ""]) if len(budget) else budget
    if len(known) == 0:
        return "no train run found"
    is_learned = learned(known)
    parts = []
    for c, n in known["git_commit"].value_counts().items():
        k = int(is_learned[known["git_commit"] == c].sum())
        parts.append(f"`{c[:12]}` ({n} train runs: {k} learned seeds, {n - k} baseline runs)")
    named = ", ".join(parts)
    if len(parts) == 1:
        return f"every train run of one commit: {named}"
    return f"**the train runs come from {len(parts)} commits**: {named} -- compare their rows with care"


def _nll_line(params: Mapping[str, Any], long: pd.DataFrame) -> str:
    ev = params["evaluate"]
    counts = long[long["metric"].isin([f"{METRIC_PREFIX}n_targets", f"{METRIC_PREFIX}nll_n_targets"])]
    ratio = []
    for _, g in counts.groupby("group"):
        v = dict(zip(g["metric"], g["value"]))
        if f"{METRIC_PREFIX}nll_n_targets" in v:
            ratio.append((v[f"{METRIC_PREFIX}nll_n_targets"], v[f"{METRIC_PREFIX}n_targets"]))
    where = ("every test target" if ev.get("nll_max_windows") is None else
             f"the targets of a seeded subset of {ev['nll_max_windows']} test windows")
    if ratio:
        frac = [a / b for a, b in ratio if b]
        where += f" ({min(frac):.0%}-{max(frac):.0%} of the test targets)" if frac else ""
    return f"KDE NLL from {ev['nll_n_samples']} samples per target (Trajectron++: 2000) on {where}"


def first_screen(params: Mapping[str, Any], long: pd.DataFrame, budget: pd.DataFrame, claims: Sequence[Claim],
                 sanity: Sequence[Sanity], metric: str) -> list[str]:
    ev, t, c = params["evaluate"], params["train"], params["report"]["claims"]
    seeds = t.get("seeds", [])
    lines = ["| | |", "|---|---|",
             f"| Data | {_data_sources(params)} |",
             f"| Protocol | `{params['protocol']}`; test split; claims compare Best-of-{max(ev['n_samples'])} `{metric}` "
             f"(lower is better); {_nll_line(params, long)} |",
             f"| Budget | {budget_line(params, budget)} |",
             f"| Code | {code_line(budget)} |",
             f"| Hyper-parameters | {hyperparameter_line(params)} |",
             f"| Seeds | {len(seeds)} per learned run ({', '.join(map(str, seeds))}); tables show the mean ± standard "
             "deviation over seeds |",
             f"| Intervals | {100 * float(c['confidence']):g} % two-sided t interval of each paired comparison: each run's "
             "seeds as a small sample (Welch-Satterthwaite degrees of freedom) plus the test targets' variance with "
             "their sequences as clusters (the same targets on both sides); analytic, no random draws "
             "(docs/results.md \"Intervals\"). **holds** = the interval excludes 0 in the claimed direction, "
             "**does not hold** = it excludes 0 the other way (a claim of several parts: after Holm's correction "
             "over its parts), **inconclusive** = it contains 0 |",
             "", "### Verdicts", "",
             "| Claim | Verdict | Comparisons: estimate [interval] | Rests on (runs compared) |", "|---|---|---|---|"]
    for cl in claims:
        numbers = "; ".join(f"{p.label}: {p.statistic} = {p.interval.text()}" for p in cl.parts) or "--"
        if cl.notes:
            numbers += "; " + "; ".join(cl.notes)
        lines.append(f"| {cl.text} | **{cl.line()}** | {numbers} | {conditions(cl.groups, budget, sanity)} |")
    flagged = [r for r in sanity if r.verdict != BEATS]
    lines += ["", f"**Sanity** (each learned run against sampled constant velocity, same test targets): "
              f"{len(sanity) - len(flagged)} of {len(sanity)} beat it with the interval"
              + (f"; marked {SANITY_MARK} in every table: "
                 f"{_listed([f'{r.group} ({r.verdict}; {training_evidence(r.group, budget)})' for r in flagged])}."
                 if flagged else ".")]
    return lines + [""]


def conditions(groups: Sequence[str], budget: pd.DataFrame, sanity: Sequence[Sanity]) -> str:
    """What a verdict rests on: whether every learned run it compares stopped on the validation
    plateau (all seeds) and beats sampled constant velocity, naming the runs that do not."""
    learned_groups = [g for g in groups if not budget[(budget["group"] == g) & learned(budget)].empty]
    if not learned_groups:
        return "--"
    plateau = {g: bool((budget.loc[budget["group"] == g, "plateaued"] == True).all())  # noqa: E712
               for g in learned_groups}
    beats = {r.group: r.verdict == BEATS for r in sanity}
    short = [g.split(":", 1)[-1] for g in learned_groups if not plateau[g]]
    worse = [g.split(":", 1)[-1] for g in learned_groups if not beats.get(g, False)]
    n = len(learned_groups)
    parts = [f"plateaued: {n - len(short)} of {n}" + (f" (**not**: {_listed(short)})" if short else ""),
             f"beat cv_sampled: {n - len(worse)} of {n}" + (f" (**not**: {_listed(worse)})" if worse else "")]
    return ("**safe**: " if not short and not worse else "") + "; ".join(parts)


def sanity_section(rows: Sequence[Sanity], metric: str, budget: pd.DataFrame | None = None) -> list[str]:
    lines = ["## Sanity: learned runs against sampled constant velocity", "",
             f"`{metric}` of the run and of `cv_sampled` on the same test targets; interval of run - cv_sampled. "
             f"**beats** = the interval is below 0; anything else is marked {SANITY_MARK} in every table. "
             "Training: whether its seeds stopped on the validation plateau and the step of each seed's kept "
             "weights (its last improvement) of its steps: a run that does not beat the baseline after a plateau "
             "is the method on these data, one whose budget ran out may be under-trained.", "",
             "| Evaluation | run | cv_sampled | run - cv_sampled [interval] | | training |", "|---|---|---|---|---|---|"]
    for r in rows:
        iv = r.interval.text() if r.interval is not None else r.note or "n/a"
        why = training_evidence(r.group, budget) if budget is not None else "--"
        lines.append(f"| {r.group} | {_f(r.value)} | {_f(r.reference)} | {iv} | {r.verdict} | {why} |")
    return lines + [""]


def nll_section(rows: Sequence[NllRow]) -> list[str]:
    """Every in-domain evaluation's KDE NLL with its interval, and whether the runs of a dataset
    have their NLL on the same number of targets (and if not, which differ)."""
    if not rows:
        return []
    metric = rows[0].metric
    lines = ["## KDE NLL with intervals", "",
             f"`test/{metric}` (nats, lower is better) from the per-target NLL of the evaluate stage's parquets: mean "
             "over seeds and the NLL targets, with its interval (seeds and test sequences, as for the claims).", "",
             "| Evaluation | NLL [interval] | NLL targets | |", "|---|---|---|---|"]
    have = [r for r in rows if r.interval is not None]
    for r in have:
        lines.append(f"| {r.group} | {r.interval.text('{:.3f}')} | {r.n_targets} | {r.note} |")
    if not have:
        lines.append("| (none) | | | |")
    missing = [r for r in rows if r.interval is None]
    if missing:
        lines += ["", f"**{len(missing)} evaluations have no per-target `{metric}`** (their parquets do not hold it, "
                  f"e.g. a run carried without the column): {_listed([r.group for r in missing])}; their NLL is the "
                  "mean over seeds of the tables only, without an interval."]
    by_dataset: dict[str, dict[str, int]] = {}
    for r in have:
        by_dataset.setdefault(r.dataset, {})[r.group] = r.n_targets
    lines.append("")
    for ds, counts in sorted(by_dataset.items()):
        if len(set(counts.values())) == 1:
            lines.append(f"- {ds}: every run has its NLL on the same {next(iter(counts.values()))} targets.")
        else:
            common = max(set(counts.values()), key=list(counts.values()).count)
            odd = [f"{g.split(':', 1)[1]} ({n})" for g, n in counts.items() if n != common]
            lines.append(f"- {ds}: **not the same NLL targets**: most runs {common}, {_listed(odd)} -- targets whose "
                         "NLL is not finite (a degenerate sample set without the bandwidth floor, "
                         "`evaluate.nll_bandwidth_floor_m`) drop out of that run's mean only.")
    return lines + [""]


def release_steps(params: Mapping[str, Any], paper: Mapping[str, Any] | None) -> dict[str, float]:
    """Each run's release schedule in optimiser steps of the same batch: the ``paper`` profile's
    ``max_steps`` for the run (its own override, else the profile's ``train.max_steps``); empty
    without the profile."""
    if not paper:
        return {}
    out = {}
    for section in ("runs", "scene_runs", "visual_runs"):
        for name in params.get(section) or {}:
            steps = paper.get(f"{section}.{name}.train.max_steps", paper.get("train.max_steps"))
            if steps:
                out[name] = float(steps)
    return out


def budget_section(budget: pd.DataFrame, release: Mapping[str, float] | None = None) -> list[str]:
    release = release or {}
    lines = ["## Training budget per run", "",
             "From each seed's MLflow train run (metrics `steps`, `plateaued`, `wall_time_s`); \"of the release\": "
             "the median steps as a share of the run's release schedule (profiles/paper.yaml, the same batch size).", "",
             "| Evaluation | seeds | steps | plateaued | train wall time (s) | of the release |", "|---|---|---|---|---|---|"]
    trained = budget[learned(budget)]
    for group, g in trained.groupby("group", sort=False):
        steps = "/".join(f"{s:.0f}" for s in g["steps"])
        plat = "/".join("yes" if p is True else "NO" if p is False else "?" for p in g["plateaued"])
        wall = "/".join(f"{w:.0f}" for w in g["wall_time_s"])
        rel = release.get(str(g["run"].iloc[0]))
        share = f"{g['steps'].median():.0f} / {rel:.0f} = {100 * g['steps'].median() / rel:.1f} %" if rel else "n/a"
        lines.append(f"| {group} | {'/'.join(map(str, g['seed']))} | {steps} | {plat} | {wall} | {share} |")
    if trained.empty:
        lines.append("| (no trained run) | | | | | |")
    return lines + [""]


def data_section(params: Mapping[str, Any], stats: Mapping[str, Any] | None) -> list[str]:
    lines = ["## Data", ""]
    for ds, spec in (params.get("datasets") or {}).items():
        source = spec.get("source", "?")
        where = "simulated by the built-in simulator (src/pvi/sim)" if source == "simulated" else f"real data at `{spec.get('raw')}`"
        recorded = (stats or {}).get(ds, {}).get("data", "n/a") if isinstance((stats or {}).get(ds), dict) else "n/a"
        lines.append(f"- **{ds}**: {where} (params `datasets.{ds}.source: {source}`, raw `{spec.get('raw')}`; "
                     f"dataset_stats.json says: {recorded}).")
    if any(spec.get("source") == "simulated" for spec in (params.get("datasets") or {}).values()):
        lines += ["", "Simulated data: the numbers below test the pipeline and the direction of the paper's "
                  "effects on synthetic interactions; they are not the paper's datasets."]
    return lines + [""]


def protocol_section(params: Mapping[str, Any]) -> list[str]:
    ev = params["evaluate"]
    return ["## Protocol", "",
            f"- Protocol `{params['protocol']}` (DESIGN.md, \"Evaluation protocol\"; `leak_free`: velocities from past "
            "positions only and model selection on the validation split; `paper`: the released code's derivatives "
            "and selection).",
            f"- Metrics on the test split: Best-of-N (N = {ev['n_samples']}, minimum per {ev['best_of']}, the first N "
            f"samples) ADE / FDE and KDE NLL (log-density clipped at {ev['nll_log_pdf_min']}, fitted on "
            f"{ev['nll_n_samples']} samples of a separate sampling pass) at t + {ev['horizons_s']} s.", ""]


PV_PARTS = ("What a P-V gain can be: on either dataset it is the sum of interaction (the ego changes where the "
            "pedestrians and bicyclists go) and of what the ego tells a model about the scene besides interaction (its "
            "heading gives the street's direction in world axes, its braking hints at a crossing). These numbers do "
            "not separate the two; the dose-response section does, on the simulator: its gain-0 row is the second "
            "part alone, the interaction part is the gain above it.")


def claims_section(claims: Sequence[Claim], metric: str) -> list[str]:
    lines = ["## Claims of the paper, checked", "",
             f"Compared metric: `test/{metric}` (lower is better), paired per-target errors from the evaluate stage's "
             "`*.targets.parquet`; means from the MLflow evaluate runs.", "",
             "| Claim | Verdict | Numbers |", "|---|---|---|"]
    for c in claims:
        numbers = "; ".join(c.details) if c.details else "--"
        lines.append(f"| {c.text} | **{c.line()}** | {numbers} |")
    if any(c.key == PV_CLAIM for c in claims):
        lines += ["", PV_PARTS]
    return lines + [""]


def _f(x: float) -> str:
    return "n/a" if math.isnan(x) else f"{x:.4f}"


def protocol_gap_section(long: pd.DataFrame, other: pd.DataFrame, metric: str, protocol: str) -> list[str]:
    lines = ["## leak_free vs paper protocol", ""]
    if other.empty:
        return lines + [f"No evaluate runs under another protocol than `{protocol}` on the current data were found in "
                        "MLflow, so the gap is not measured. To produce them: " + PROTOCOL_HOWTO, ""]
    key = METRIC_PREFIX + metric
    ours = long[(long["experiment"] == IN_DOMAIN) & (long["metric"] == key)].set_index(["dataset", "run"])["value"]
    theirs = aggregate_seeds(other)
    lines += [f"`test/{metric}` (means over the seeds found); gap = paper - leak_free.", "",
              "| Dataset | Run | leak_free | paper | gap |", "|---|---|---|---|---|"]
    for r in theirs[theirs["metric"] == key].itertuples(index=False):
        here = float(ours.get((r.dataset, r.run), math.nan))
        by = {protocol: here, r.protocol: float(r.value)}
        lf, pa = by.get("leak_free", math.nan), by.get("paper", math.nan)
        lines.append(f"| {r.dataset} | {r.run} | {lf:.4f} | {pa:.4f} | {pa - lf:+.4f} |")
    return lines + [""]


def outputs_section(written: Sequence[Path], root: Path) -> list[str]:
    lines = ["## Outputs", ""]
    for p in written:
        try:
            rel = Path(p).resolve().relative_to(root.resolve())
        except ValueError:
            rel = Path(p)
        lines.append(f"- `{rel.as_posix()}`")
    return lines + ["", "`dvc plots show` renders the training curves and error-vs-distance data (dvc.yaml `plots:`).", ""]


def write_report(path: Path, params: Mapping[str, Any], stats: Mapping[str, Any] | None, claims: Sequence[Claim],
                 long: pd.DataFrame, other: pd.DataFrame, metric: str, written: Sequence[Path],
                 budget: pd.DataFrame, sanity: Sequence[Sanity], nll: Sequence[NllRow] = (),
                 paper_profile: Mapping[str, Any] | None = None, dose: DoseResult | None = None) -> Path:
    """REPORT.md; ``long``: the seed-aggregated table, ``other``: per-seed runs of the other protocol,
    ``budget``: ``pvi.report.results.collect_budget``, ``dose``: ``pvi.report.dose.dose_response`` (its
    section follows the claims; None: no section)."""
    runs = long.drop_duplicates("group")
    learned = runs[~runs["method"].isin(BASELINES)]
    head = ["# Euro-PVI reproduction: report", "",
            "Generated by the `report` stage (pipeline/report.py) from the MLflow runs and the per-target errors of the "
            f"current data and params: {int((runs['experiment'] == IN_DOMAIN).sum())} in-domain evaluations "
            f"({int((learned['experiment'] == IN_DOMAIN).sum())} of learned methods), "
            f"{int((runs['experiment'] != IN_DOMAIN).sum())} transfer / joint / dose evaluations. Do not edit by hand; "
            "docs/results.md explains how to read it.", ""]
    body = (head + first_screen(params, long, budget, claims, sanity, metric) + sanity_section(sanity, metric, budget)
            + nll_section(nll) + budget_section(budget, release_steps(params, paper_profile)) + data_section(params, stats) + protocol_section(params)
            + claims_section(claims, metric) + (dose_section(dose, path.parent, budget) if dose is not None else [])
            + protocol_gap_section(long, other, metric, params["protocol"])
            + outputs_section(written, path.parent.parent))
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(body))
    return path
