"""The dose-response experiment's report (``pvi.experiments.dose``; REPORT.md "Dose-response: can the
pipeline see P-V?").

A positive / negative control of the P-V input: the simulator's ``ego_reaction_gain`` is swept
(params ``dose.gains``), the same runs (``dose.runs``: per method P-P and P-P+P-V) are trained and
evaluated on each gain's windows (experiment ``dose``, dataset ``europvi_g<gain>``).  Per gain and
method:

* the **P-V gain** = mean FDE(P-P) - mean FDE(P-P+P-V) (``report.claims.metric``; positive: P-V
  helps), paired on the gain's test targets (``pvi.report.intervals``), verdict against "positive";
  the first P-P+P-V run of a method in ``dose.runs`` is its pair; each further one (an ablation, e.g.
  ``jbcvae_pppv_plan``: the ego's future as an input) is its own comparison with the method's P-P run,
  labelled ``<method> / <run>``;
* the **interaction part** = gain(g) - gain(0) for every g > 0 when 0 is a gain: the simulations of
  two gains are independent populations, so their variances add (its interval is wider than either
  gain's own).  At gain 0 the pedestrians ignore the ego: whatever P-V gain remains is what the ego
  tells a model besides interaction (its heading, its braking).  The interaction part must grow with
  the ego's measured effect (the simulator's counterfactual: ``<dataset>.json`` in the effect folder,
  ``read_effects``; dvc.yaml's dose_effect stages: ``reports/metrics/dose/effect/``);
* the **trend**: with the gains ordered by the measured effect (by the gain where an effect file is
  missing), the steps gain(next) - gain(previous) with their intervals: the interaction part grows
  monotonically in the estimates when every step's estimate is > 0, and the intervals say so when
  every step holds.

Beside each run the **failed seeds** (``seed_failures``): those whose best validation value is more than
``FAILED_SEED_MARGIN`` (20 %) above the median of the run's seeds; they are counted, never dropped.

The same P-V gain and interaction part are repeated under ``other_metrics`` (Best-of-fewest-samples and
the KDE NLL at the same horizon: ``DoseResult.others``, one table in the section), so a missing
interaction part can be told apart from the Best-of-N metric's blind spot.

Missing evaluations are named (as the claims do), never a crash.  Written: the figure
``dose_response.png``, ``<tables>/dose_response.{json,md}`` (the regression check's numbers) and the
REPORT.md section (``dose_section``).
"""
from __future__ import annotations

import json
import logging
import math
import os
import re
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import pandas as pd

from pvi.experiments.dose import EXPERIMENT, dataset_name, gain_of
from pvi.report.claims import BASELINES, ClaimConfig, _f, _interval_record, _Lookup, _sel
from pvi.report.intervals import FAILS, HOLDS, INCONCLUSIVE, Arm, Interval
from pvi.report.results import GROUP_KEYS, aggregate_seeds
from pvi.report.tables import to_markdown

log = logging.getLogger(__name__)

NOT_EVALUATED = "not evaluated"
TITLE = "## Dose-response: can the pipeline see P-V?"
NOT_RUN = "Not run in this profile: `make repro PROFILE=dose` runs it (README)"
FIGURE = "dose_response.png"
TABLE = "dose_response"
NOT_PLATEAU_MARK = "*"
# a seed "failed" when its best validation value (the selection metric at its kept weights) is more than this
# fraction above the median of its run's seeds; fixed before the 5-seed dose measurement (docs/experiments.md)
FAILED_SEED_MARGIN = 0.20
FAILED_COLUMN = "failed seeds P-P / P-P+P-V"


@dataclass(frozen=True)
class DoseConfig:
    """params ``dose`` (``gains``, ``runs``) resolved through params ``runs``."""

    gains: tuple[float, ...]
    methods: dict[str, dict[bool, dict[str, str]]]  # method -> {pv: selection (tags + run key)}
    notes: tuple[str, ...] = ()  # runs of dose.runs that could not be used, and why


def dose_config(params: Mapping[str, Any]) -> DoseConfig:
    dose = params.get("dose") or {}
    gains = tuple(sorted(dict.fromkeys(float(g) for g in (dose.get("gains") or []))))
    specs = params.get("runs") or {}
    methods: dict[str, dict[bool, dict[str, str]]] = {}
    extra: list[tuple[str, str, dict[str, str]]] = []  # (method, run key, selection) of further P-P+P-V runs
    notes = []
    for key in dose.get("runs") or ():
        spec = specs.get(key)
        if not isinstance(spec, Mapping) or "method" not in spec:
            notes.append(f"run {key} of dose.runs is not a run of params runs")
            continue
        pp, pv = bool(spec.get("pp")), bool(spec.get("pv"))
        if spec["method"] in BASELINES:  # e.g. cv_sampled for the sanity rows: not a pair
            continue
        if not pp:
            notes.append(f"run {key} of dose.runs has pp false (the pair is P-P vs P-P+P-V)")
            continue
        arm = methods.setdefault(str(spec["method"]), {})
        sel = {**_sel(str(spec["method"]), pp, pv, str(spec.get("visual", "none"))), "run": key}
        if pv in arm:
            if pv:  # a further P-P+P-V run of the method (an ablation): its own comparison with the method's P-P run
                extra.append((str(spec["method"]), key, sel))
                continue
            notes.append(f"run {key} of dose.runs: {spec['method']} already has a P-P run ({arm[pv]['run']})")
            continue
        arm[pv] = sel
    for method, key, sel in extra:
        methods[comparison_label(method, key)] = {True: sel, **{k: v for k, v in methods[method].items() if not k}}
    return DoseConfig(gains, methods, tuple(notes))


def comparison_label(method: str, run: str) -> str:
    """The row label of a further P-P+P-V run ``run`` of ``method`` compared with the method's P-P run."""
    return f"{method} / {run}"


@dataclass(frozen=True)
class Effect:
    """The simulator's counterfactual effect of the ego at one gain (``<dataset>.json``)."""

    gain: float
    dataset: str
    horizon_s: float  # the last horizon
    mean_m: float  # mean displacement the ego causes at the last horizon
    lo: float  # its interval (NaN: none in the file)
    hi: float
    share_above: float  # share of agent branches moved > 0.5 m at the last horizon
    sequences: int | None
    path: str

    def text(self) -> str:
        ci = f" [{self.lo:.3f}, {self.hi:.3f}]" if math.isfinite(self.lo) and math.isfinite(self.hi) else ""
        return f"{self.mean_m:.3f}{ci}"


def _num(x: Any) -> float:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return math.nan
    return v


def read_effects(folder: str | Path | None, gains: Sequence[float]) -> tuple[dict[float, Effect], list[str]]:
    """The effect file ``<folder>/<dataset>.json`` of every gain (absent or unreadable: a note, no entry)."""
    out: dict[float, Effect] = {}
    notes: list[str] = []
    if folder is None:
        return out, (["no effect folder given: the ego effects are n/a"] if gains else [])
    for g in gains:
        ds = dataset_name(g)
        path = Path(folder) / f"{ds}.json"
        if not path.exists():
            notes.append(f"no effect file {path} (the ego effect of {ds} is n/a)")
            continue
        try:
            data = json.loads(path.read_text())
            means = list(data["mean_m"])
            horizons = list(data.get("horizons_s") or [math.nan] * len(means))
            ci = data.get("mean_m_ci") or [math.nan, math.nan]
            out[g] = Effect(g, ds, _num(horizons[-1]), _num(means[-1]), _num(ci[0]), _num(ci[1]),
                            _num(data.get("share_above_0_5m")),
                            int(data["sequences"]) if isinstance(data.get("sequences"), (int, float)) else None, str(path))
        except (ValueError, KeyError, IndexError, TypeError, AttributeError) as exc:
            notes.append(f"{path}: not readable ({type(exc).__name__}: {exc}); the ego effect of gain {g:g} is n/a")
    return out, notes


@dataclass
class DoseRow:
    """One gain and method: P-P vs P-P+P-V."""

    gain: float
    dataset: str
    method: str
    groups: tuple[str | None, str | None]  # (P-P, P-P+P-V) evaluations
    pp: float  # mean over seeds of the metric
    pv: float
    pv_gain: Interval | None  # of P-P - P-P+P-V
    interaction: Interval | None = None  # of gain(g) - gain(0); None at gain 0 or without gain 0
    missing: list[str] = field(default_factory=list)
    note: str = ""

    @property
    def gain_verdict(self) -> str:
        return self.pv_gain.verdict("positive") if self.pv_gain is not None else NOT_EVALUATED

    @property
    def interaction_verdict(self) -> str:
        return self.interaction.verdict("positive") if self.interaction is not None else NOT_EVALUATED


@dataclass
class Trend:
    """Whether a method's P-V gain grows with the measured ego effect."""

    method: str
    order_by: str  # "measured effect" | "gain" (an effect file missing)
    order: list[float]  # the gains in that order
    steps: list[tuple[float, float, Interval]]  # (from gain, to gain, interval of gain(to) - gain(from))
    note: str = ""

    @property
    def monotone(self) -> bool | None:
        """Every step's estimate > 0 (None: fewer than one step)."""
        if not self.steps:
            return None
        return all(iv.estimate > 0 for _, _, iv in self.steps)

    @property
    def verdict(self) -> str:
        """``holds``: every step holds; ``does not hold``: a step does not hold; else inconclusive."""
        if not self.steps:
            return NOT_EVALUATED
        vs = [iv.verdict("positive") for _, _, iv in self.steps]
        return FAILS if FAILS in vs else HOLDS if all(v == HOLDS for v in vs) else INCONCLUSIVE


@dataclass
class DoseResult:
    ran: bool
    metric: str
    gains: tuple[float, ...]
    rows: list[DoseRow] = field(default_factory=list)
    effects: dict[float, Effect] = field(default_factory=dict)
    trends: list[Trend] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    figure: Path | None = None  # set by the caller once plotted
    others: dict[str, "DoseResult"] = field(default_factory=dict)  # the same contrast under ``other_metrics``

    @property
    def missing(self) -> list[str]:
        return list(dict.fromkeys(m for r in self.rows for m in r.missing))


def _seed_aggregated(long: pd.DataFrame) -> pd.DataFrame:
    """``long`` with one row per evaluation and metric (the per-seed table is aggregated)."""
    if len(long) and long.duplicated(GROUP_KEYS).any():
        return aggregate_seeds(long)
    return long


def other_metrics(metric: str, params: Mapping[str, Any]) -> list[str]:
    """The test metrics the section repeats the contrast under, besides ``metric`` (e.g. ``fde_3s_n20``):
    the same error under the smallest Best-of-N of params ``evaluate.n_samples`` (with few samples a model
    is rewarded for knowing which way an agent goes, not for covering every way) and the KDE NLL at the
    same horizon (the whole predicted distribution), when ``evaluate.nll_n_samples`` is set."""
    m = re.fullmatch(r"(ade|fde)_(.+)_n(\d+)", metric)
    if not m:
        return []
    ev = params.get("evaluate") or {}
    ns = sorted(int(n) for n in ev.get("n_samples") or ())
    out = [f"{m.group(1)}_{m.group(2)}_n{ns[0]}"] if ns and ns[0] != int(m.group(3)) else []
    return out + ([f"nll_{m.group(2)}"] if ev.get("nll_n_samples") else [])


def dose_response(long: pd.DataFrame, store: Any, cfg: ClaimConfig, params: Mapping[str, Any],
                  effects_dir: str | Path | None, others: bool = True) -> DoseResult:
    """Every gain's and method's P-V gain and interaction part (module docstring).  ``long``: the
    results long table with the experiments' rows (per-seed or seed-aggregated), ``store``: its
    ``TargetStore``; ``others``: also under each of ``other_metrics`` (``DoseResult.others``)."""
    long = _seed_aggregated(long)
    if others:
        res = dose_response(long, store, cfg, params, effects_dir, others=False)
        if res.ran:
            res.others = {m: dose_response(long, store, replace(cfg, metric=m), params, effects_dir, others=False)
                          for m in other_metrics(cfg.metric, params)}
        return res
    dcfg = dose_config(params)
    rows_present = "experiment" in long.columns and bool((long["experiment"] == EXPERIMENT).any())
    res = DoseResult(ran=bool(dcfg.gains) and rows_present, metric=cfg.metric, gains=dcfg.gains)
    if not res.ran:
        if rows_present and not dcfg.gains:
            res.notes.append("dose evaluations exist but params dose.gains is empty: not reported")
        return res
    found = sorted({g for g in map(gain_of, long.loc[long["experiment"] == EXPERIMENT, "dataset"].unique())
                    if g is not None} - set(dcfg.gains))
    if found:
        res.notes.append(f"dose evaluations of gains not in params dose.gains left out: {', '.join(f'{g:g}' for g in found)}")
    res.notes += list(dcfg.notes)
    res.effects, notes = read_effects(effects_dir, dcfg.gains)
    res.notes += notes
    arms: dict[tuple[float, str], dict[str, Arm]] = {}
    for method, sels in dcfg.methods.items():
        if set(sels) != {False, True}:
            res.notes.append(f"{method}: dose.runs has no {'P-P+P-V' if False in sels else 'P-P'} run")
            continue
        for g in dcfg.gains:
            ds = dataset_name(g)
            look = _Lookup(long, store, cfg)
            a, b = look.group(EXPERIMENT, ds, sels[False]), look.group(EXPERIMENT, ds, sels[True])
            row = DoseRow(g, ds, method, (a, b), look.mean(a) if a else math.nan, look.mean(b) if b else math.nan,
                          None, missing=list(look.missing))
            if a and b:
                try:
                    pair = look.arms(ds, {"pp": a, "pv": b})
                    row.pv_gain = look.interval(pair, lambda v: v["pp"] - v["pv"], f"dose/{ds}/{method}")
                    arms[(g, method)] = pair
                except (ValueError, FileNotFoundError) as exc:
                    row.note = str(exc)
            res.rows.append(row)
    base = 0.0 if 0.0 in dcfg.gains else None
    for r in res.rows:
        if base is None or r.gain == base or (r.gain, r.method) not in arms or (base, r.method) not in arms:
            continue
        r.interaction = _step(_Lookup(long, store, cfg), arms, r.method, base, r.gain, f"dose/interaction/{r.dataset}")
    for method in dict.fromkeys(r.method for r in res.rows):
        res.trends.append(_trend(long, store, cfg, arms, method, dcfg.gains, res.effects, base))
    return res


def _step(look: _Lookup, arms: Mapping[tuple[float, str], Mapping[str, Arm]], method: str, lo: float, hi: float,
          key: str) -> Interval:
    """The interval of gain(hi) - gain(lo) (two independent populations)."""
    both = {f"hi_{k}": v for k, v in arms[(hi, method)].items()}
    both.update({f"lo_{k}": v for k, v in arms[(lo, method)].items()})
    return look.interval(both, lambda v: (v["hi_pp"] - v["hi_pv"]) - (v["lo_pp"] - v["lo_pv"]), f"{key}/{method}")


def _trend(long: pd.DataFrame, store: Any, cfg: ClaimConfig, arms: Mapping[tuple[float, str], Mapping[str, Arm]],
           method: str, gains: Sequence[float], effects: Mapping[float, Effect], base: float | None) -> Trend:
    have = [g for g in gains if (g, method) in arms]
    by_effect = all(g in effects and math.isfinite(effects[g].mean_m) for g in have)
    order = sorted(have, key=(lambda g: (effects[g].mean_m, g)) if by_effect else (lambda g: g))
    if base is not None and base in order:  # the negative control first: the steps start at gain 0
        order = [base] + [g for g in order if g != base]
    look = _Lookup(long, store, cfg)
    steps = [(a, b, _step(look, arms, method, a, b, f"dose/step/{a:g}-{b:g}")) for a, b in zip(order, order[1:])]
    note = "" if len(have) == len(gains) else f"gains without both evaluations left out: " \
        f"{', '.join(f'{g:g}' for g in gains if g not in have)}"
    if by_effect and base in order and effects[base].mean_m > min(effects[g].mean_m for g in order):
        note = (note + "; " if note else "") + "the measured effect at gain 0 is not the smallest"
    return Trend(method, "measured effect" if by_effect else "gain", order, steps, note)


# ----------------------------------------------------------------------------------------------
# outputs


def _iv(iv: Interval | None) -> str:
    return iv.text() if iv is not None else "n/a"


def _effect_cells(e: Effect | None) -> tuple[str, str]:
    if e is None:
        return "n/a", "n/a"
    share = f"{100 * e.share_above:.1f} %" if math.isfinite(e.share_above) else "n/a"
    return e.text(), share


def horizon_of(res: DoseResult) -> float:
    hs = [e.horizon_s for e in res.effects.values() if math.isfinite(e.horizon_s)]
    return hs[-1] if hs else 3.0


def table(res: DoseResult, not_plateaued: set[str] | None = None,
          failures: Mapping[str, tuple[int, int]] | None = None) -> pd.DataFrame:
    """The section's table (one row per gain and method); ``failures`` (``seed_failures``) adds its column."""
    marks = not_plateaued or set()
    h = horizon_of(res)
    rows = []
    for r in res.rows:
        eff, share = _effect_cells(res.effects.get(r.gain))
        mark = [NOT_PLATEAU_MARK if g in marks else "" for g in r.groups]
        if r.pv_gain is None:
            why = r.note or (f"missing: {', '.join(r.missing)}" if r.missing else "")
            verdict = f"{NOT_EVALUATED} ({why})" if why else NOT_EVALUATED
        else:
            verdict = r.gain_verdict
        inter = "--" if r.interaction is None and r.gain == 0.0 else _iv(r.interaction)
        rows.append({"gain": f"{r.gain:g}", f"ego effect @{h:g}s mean (m) [interval]": eff, "share > 0.5 m": share,
                     "method": r.method, "P-P": _f(r.pp) + mark[0], "P-P+P-V": _f(r.pv) + mark[1],
                     "P-V gain [95 % interval]": _iv(r.pv_gain), "verdict": verdict,
                     "interaction part (gain - gain at 0) [interval]": inter,
                     "interaction verdict": "--" if r.interaction is None else r.interaction_verdict})
        if failures is not None:
            rows[-1][FAILED_COLUMN] = " / ".join(_failed_text(failures.get(g) if g else None) for g in r.groups)
    return pd.DataFrame(rows)


def _failed_text(f: tuple[int, int] | None) -> str:
    return f"{f[0]} of {f[1]}" if f is not None else "n/a"


def seed_failures(res: DoseResult, budget: pd.DataFrame | None) -> dict[str, tuple[int, int]]:
    """Per compared learned evaluation: (its seeds whose best validation value is more than
    ``FAILED_SEED_MARGIN`` above the median over its seeds, its seeds with a value); evaluations with
    fewer than two such seeds are left out.  ``budget``: ``pvi.report.results.collect_budget``."""
    if budget is None or budget.empty or "selected_value" not in budget:
        return {}
    from pvi.report.document import distinct_trainings, learned

    out = {}
    for g in dict.fromkeys(g for r in res.rows for g in r.groups if g):
        v = distinct_trainings(budget[(budget["group"] == g) & learned(budget)])["selected_value"].astype(float)
        v = v[np.isfinite(v)]
        if len(v) >= 2:
            out[g] = (int((v > (1.0 + FAILED_SEED_MARGIN) * v.median()).sum()), len(v))
    return out


def _markdown(t: pd.DataFrame) -> str:
    """The table with the report's header (both verdict columns read "verdict")."""
    return to_markdown(t, [c if c != "interaction verdict" else "verdict" for c in t.columns])


def trend_lines(res: DoseResult) -> list[str]:
    out = []
    for t in res.trends:
        if not t.steps:
            out.append(f"- {t.method}: fewer than two gains evaluated: no trend." + (f" ({t.note})" if t.note else ""))
            continue
        chain = "; ".join(f"{a:g} to {b:g}: {iv.text()}" for a, b, iv in t.steps)
        est = "monotonically (every step > 0)" if t.monotone else "**not monotonically** (a step <= 0)"
        say = {HOLDS: "the intervals say so (every step holds)",
               FAILS: "**a step does not hold** (the gain falls with the effect)",
               INCONCLUSIVE: "the intervals do not allow saying so (a step is inconclusive)"}[t.verdict]
        out.append(f"- {t.method}, gains in order of the {t.order_by} ({', '.join(f'{g:g}' for g in t.order)}): "
                   f"the P-V gain (from gain 0 on: the interaction part) grows {est} in the estimates; {say}. "
                   f"Steps gain(next) - gain(previous): {chain}"
                   + (f" ({t.note})" if t.note else "") + ".")
    return out


def record(res: DoseResult, failures: Mapping[str, tuple[int, int]] | None = None) -> dict[str, Any]:
    """The machine-readable numbers (``<tables>/dose_response.json``); ``failures``: ``seed_failures``
    (each row's ``failed_seeds``: [failed, seeds] of P-P and of P-P+P-V, null where unknown)."""
    def fin(x: float) -> float | None:
        return float(x) if math.isfinite(x) else None

    out: dict[str, Any] = {"ran": res.ran, "metric": res.metric, "gains": list(res.gains), "missing": res.missing,
                           "notes": res.notes, "effects": {}, "rows": {}, "trends": {}}
    for g, e in sorted(res.effects.items()):
        out["effects"][e.dataset] = {"gain": g, "horizon_s": fin(e.horizon_s), "mean_m": fin(e.mean_m), "lo": fin(e.lo),
                                     "hi": fin(e.hi), "share_above_0_5m": fin(e.share_above), "sequences": e.sequences}
    for r in res.rows:
        out["rows"][f"{r.dataset}/{r.method}"] = {
            "gain": r.gain, "dataset": r.dataset, "method": r.method, "pp_group": r.groups[0], "pv_group": r.groups[1],
            "pp": fin(r.pp), "pv": fin(r.pv),
            "pv_gain": _interval_record(r.pv_gain, r.gain_verdict) if r.pv_gain is not None else None,
            "interaction": (_interval_record(r.interaction, r.interaction_verdict) if r.interaction is not None else None),
            "missing": r.missing, "note": r.note}
        if failures is not None:
            out["rows"][f"{r.dataset}/{r.method}"]["failed_seeds"] = {
                arm: (list(failures[g]) if g in failures else None) for arm, g in zip(("pp", "pv"), r.groups)}
    for t in res.trends:
        out["trends"][t.method] = {"order_by": t.order_by, "order": t.order, "monotone": t.monotone, "verdict": t.verdict,
                                   "steps": [{"from": a, "to": b, **_interval_record(iv, iv.verdict("positive"))}
                                             for a, b, iv in t.steps], "note": t.note}
    if res.others:
        out["other_metrics"] = {m: {k: {f: v[f] for f in ("pp", "pv", "pv_gain", "interaction")}
                                    for k, v in record(o)["rows"].items()} for m, o in res.others.items()}
    return out


def write_tables(res: DoseResult, folder: Path, budget: pd.DataFrame | None = None) -> list[Path]:
    """``<folder>/dose_response.{json,md}``; with ``budget`` (``collect_budget``) the seed failures too."""
    folder.mkdir(parents=True, exist_ok=True)
    js, md = folder / f"{TABLE}.json", folder / f"{TABLE}.md"
    failures = seed_failures(res, budget) if budget is not None else None
    js.write_text(json.dumps(record(res, failures), indent=1, sort_keys=True) + "\n")
    t = table(res, failures=failures)
    md.write_text((_markdown(t) if len(t) else NOT_RUN if not res.ran else "(no evaluations)") + "\n")
    return [js, md]


def plot(res: DoseResult, path: Path, dpi: int) -> Path:
    """x: the measured ego effect at the last horizon (its interval as horizontal bars); y: the P-V
    gain (left) and the interaction part (right) with their intervals, one series per method."""
    from pvi.report.figures import _figure_module, _placeholder, _save

    usable = [r for r in res.rows if r.pv_gain is not None and math.isfinite(r.pv_gain.estimate)]
    if not res.ran or not usable:
        why = "not run in this profile" if not res.ran else "no gain with both evaluations"
        return _placeholder(path, f"Dose-response: {why}", dpi)
    by_effect = all(r.gain in res.effects and math.isfinite(res.effects[r.gain].mean_m) for r in usable)
    h = horizon_of(res)
    plt = _figure_module()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), sharex=True)

    def xy(r: DoseRow, iv: Interval) -> tuple[float, list[float], float, list[float]]:
        e = res.effects.get(r.gain)
        x = e.mean_m if by_effect and e is not None else r.gain
        xe = ([x - e.lo, e.hi - x] if by_effect and e is not None and math.isfinite(e.lo) and math.isfinite(e.hi)
              else [0.0, 0.0])
        ye = [iv.estimate - iv.lo, iv.hi - iv.estimate] if math.isfinite(iv.lo) and math.isfinite(iv.hi) else [0.0, 0.0]
        return x, xe, iv.estimate, ye

    for panel, (ax, attr, ylabel) in enumerate(((axes[0], "pv_gain", f"P-V gain: {res.metric}(P-P) - (P-P+P-V) (m)"),
                                                (axes[1], "interaction", "interaction part: gain(g) - gain(0) (m)"))):
        for i, method in enumerate(dict.fromkeys(r.method for r in usable)):
            pts = sorted((xy(r, getattr(r, attr)) + (r.gain,) for r in usable
                          if r.method == method and getattr(r, attr) is not None), key=lambda p: p[0])
            if not pts:
                continue
            x, xe, y, ye, g = zip(*pts)
            ax.errorbar(x, y, xerr=np.array(xe).T, yerr=np.array(ye).T, fmt=("-o", "--s", "-.^", ":d")[i % 4],
                        capsize=3, label=method, color=f"C{i}", alpha=0.85)
            for xi, yi, gi in zip(x, y, g):
                ax.annotate(f"g={gi:g}", (xi, yi), textcoords="offset points", xytext=(4, 4), fontsize=7)
        ax.axhline(0.0, color="k", lw=0.6)
        ax.set_ylabel(ylabel, fontsize=8)
        ax.set_xlabel(f"measured ego effect: mean displacement @ {h:g} s (m)" if by_effect
                      else "ego_reaction_gain (no effect file for every gain)")
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
        elif panel == 1:
            ax.text(0.5, 0.5, "no interaction part (gain 0 not evaluated)", ha="center", va="center",
                    transform=ax.transAxes, fontsize=8)
    return _save(fig, path, dpi)


def not_plateaued(res: DoseResult, budget: pd.DataFrame | None) -> dict[str, str]:
    """The compared learned evaluations whose seeds did not all stop on the validation plateau ->
    their training evidence (``pvi.report.document.training_evidence``)."""
    if budget is None or budget.empty:
        return {}
    from pvi.report.document import learned, training_evidence

    out = {}
    for g in dict.fromkeys(g for r in res.rows for g in r.groups if g):
        b = budget[(budget["group"] == g) & learned(budget)]
        if len(b) and not bool((b["plateaued"] == True).all()):  # noqa: E712 (None: not logged)
            out[g] = training_evidence(g, budget)
    return out


def other_metrics_lines(res: DoseResult) -> list[str]:
    """The same P-V gain and interaction part under ``other_metrics`` (one table: ``table``'s rows of each
    metric with an evaluation, without the ego-effect columns), so a reader can see whether a missing
    interaction part is the Best-of-N metric's blind spot."""
    parts = []
    for metric, o in res.others.items():
        t = table(o)
        t = t[[r.pv_gain is not None or r.interaction is not None for r in o.rows]]
        t = t.drop(columns=[c for c in t.columns if c.startswith("ego effect") or c == "share > 0.5 m"])
        t.insert(0, "metric", f"`{metric}`")
        parts.append(t)
    rows = pd.concat(parts, ignore_index=True) if parts else pd.DataFrame()
    if rows.empty:
        return []
    return [f"The same contrast under the other test metrics (the table above: `{res.metric}`). With few samples a "
            "model gains from knowing which way an agent goes rather than from covering every way; the KDE NLL "
            "scores the whole predicted distribution (on the `evaluate.nll_max_windows` subset of the test windows; "
            "nats, lower is better, so a positive gain is a better likelihood with P-V):", "",
            _markdown(rows).rstrip("\n"), ""]


def _shown(path: Path) -> str:
    """``path`` relative to the working directory (the repository root under DVC) when inside it."""
    try:
        return path.resolve().relative_to(Path.cwd().resolve()).as_posix()
    except ValueError:
        return path.as_posix()


def dose_section(res: DoseResult | None, report_dir: Path | None = None, budget: pd.DataFrame | None = None) -> list[str]:
    """REPORT.md's section (module docstring); ``report_dir``: REPORT.md's folder (the figure link)."""
    lines = [TITLE, ""]
    if res is None or not res.ran:
        return lines + [NOT_RUN + ".", ""]
    h = horizon_of(res)
    paths = [e.path for e in res.effects.values()]
    where = f"`{_shown(Path(paths[0]).parent)}/`" if paths else "no effect file found"
    lines += [f"A positive / negative control of the P-V input: the simulator's `ego_reaction_gain` is swept "
              f"(params `dose.gains`: {', '.join(f'{g:g}' for g in res.gains)}) and each method is trained P-P and "
              "P-P+P-V on every gain's windows; at gain 0 the pedestrians ignore the ego, so whatever P-V gain remains "
              "is what the ego tells a model besides interaction -- its heading and its braking; the interaction part "
              "is the gain at g minus the gain at 0 and must grow with the measured effect.", "",
              f"P-V gain = `test/{res.metric}`(P-P) - `test/{res.metric}`(P-P+P-V) (positive: P-V helps), paired on the "
              "gain's test targets; the interaction part adds the variances of two independent simulations. Ego "
              f"effect: the simulator's counterfactual ({where}): the mean displacement of "
              f"the agents at t + {h:g} s that the ego causes, its 95 % interval (sequences as clusters), and the share "
              "of agents moved more than 0.5 m. **holds** = the interval is above 0, **does not hold** = below 0, "
              "**inconclusive** = it contains 0.", ""]
    plateau = not_plateaued(res, budget)
    failures = seed_failures(res, budget) if budget is not None else None
    t = table(res, set(plateau), failures)
    lines += [_markdown(t).rstrip("\n") if len(t) else "(no method with both a P-P and a P-P+P-V run in `dose.runs`)", ""]
    if failures:
        lines += [f"Failed seeds: the seeds of a run whose best validation value (its selection metric at the kept "
                  f"weights) is more than {100 * FAILED_SEED_MARGIN:g} % above the median of its seeds (a margin fixed "
                  "before the measurement); they stay in every mean and interval above.", ""]
    if plateau:
        lines += [f"{NOT_PLATEAU_MARK} not every seed stopped on the validation plateau (the number may still improve): "
                  + "; ".join(f"{g.split(':', 1)[-1]} ({why})" for g, why in plateau.items()) + ".", ""]
    if res.missing:
        lines += [f"**Missing evaluations**: {', '.join(res.missing)}.", ""]
    if res.figure is not None:
        rel = os.path.relpath(Path(res.figure).resolve(), Path(report_dir).resolve()) if report_dir else str(res.figure)
        lines += [f"![Dose-response]({Path(rel).as_posix()})", ""]
    if 0.0 not in res.gains:
        lines += ["Gain 0 is not among `dose.gains`: no interaction part (no negative control).", ""]
    lines += ["Does the P-V gain grow with the measured effect?", ""] + trend_lines(res) + [""]
    lines += other_metrics_lines(res)
    if res.notes:
        lines += ["Notes: " + "; ".join(res.notes) + ".", ""]
    return lines
