"""The paper's claims, and a sanity check of every learned row, with 95 % intervals.

Every check reads the seed-aggregated results table (``pvi.report.results.aggregate_seeds``),
finds its evaluations by tags (``pvi.report.paper.select_run``), and compares PAIRED per-target
errors of the same test targets (``pvi.report.intervals``: a t interval over seeds with the
sequence-cluster variance of the targets).  A comparison ("part") is **holds** when the interval of
its statistic excludes 0 in the claimed direction, **does not hold** when it excludes 0 the other
way, else **inconclusive**.  A claim is **does not hold** if a part does not hold after Holm's
correction over its parts, **holds** if every part holds and no run is missing, **not evaluated**
(naming the missing runs) if runs are missing and no part failed, else **inconclusive**.  The
compared metric is ``report.claims.metric`` (lower is better).

* ``jbcvae_beats_tpp``: FDE(Joint-beta-cVAE P-P+P-V) - FDE(Trajectron++ P-P+P-V) < 0, each dataset.
* ``pv_gain_larger_on_europvi``: for each of Social-GAN, SoPhie, Trajectron++, Joint-beta-cVAE, the
  relative P-V gain g = (FDE(P-P) - FDE(P-P+P-V)) / FDE(P-P) is larger on Euro-PVI:
  g(europvi) - g(nuscenes) > 0 (datasets resampled independently).
* ``transfer_worse``: like with like -- on the Euro-PVI test windows at 2 Hz (the same observation
  for both), FDE(trained on Euro-PVI @ 2 Hz) - FDE(trained on nuScenes) < 0, for Trajectron++ and
  Joint-beta-cVAE (P-P+P-V) (experiment ``transfer``, ``train_dataset`` europvi_2hz / nuscenes).
* ``error_vs_distance``: for Joint-beta-cVAE (P-P+P-V) and beta-cVAE: on Euro-PVI the closest
  populated closest-approach bin has the largest error (closest - max of the others > 0); on
  nuScenes the error is flat ((max - min) / mean over the populated bins - ``flat_max_rel_range``
  < 0).  Bins: ``evaluate.distance_bins_m``; populated: at least ``min_bin_targets`` targets.
* ``camera_lidar_helps``: FDE(Joint-beta-cVAE + camera + lidar) - FDE(Joint-beta-cVAE P-P+P-V) < 0
  on Euro-PVI.
* ``beta_cvae_beats_cvae``: FDE(beta-cVAE) - FDE(cVAE) < 0, each dataset.

``sanity``: every learned evaluation against sampled constant velocity (``cv_sampled``) on the same
test targets: FDE(learned) - FDE(cv_sampled); "beats" only when the interval is below 0.  A noisy
constant-velocity model is known to match many learned predictors on pedestrian data; rows that do
not beat it are marked in every table (``flagged``).
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import pandas as pd

from pvi.metrics import approach_bins
from pvi.report.intervals import (
    FAILS, HOLDS, INCONCLUSIVE, Arm, Interval, IntervalConfig, TargetStore, cluster_codes, holm, interval,
)
from pvi.report.paper import METRIC_PREFIX, select_run, source_runs
from pvi.report.results import IN_DOMAIN

NOT_EVALUATED = "not evaluated"
EUROPVI, NUSCENES, EUROPVI_2HZ = "europvi", "nuscenes", "europvi_2hz"
CA_BIN = re.compile(r"^ca_(?:(?P<lo>[\d.]+)-(?P<hi>[\d.]+)m|ge(?P<ge>[\d.]+)m|lt(?P<lt>[\d.]+)m)$")
BASELINES = ("cv", "cv_sampled")  # parameter-free methods (no sanity row, never flagged)
SANITY_REF = "cv_sampled"
BEATS, WORSE, NO_REF = "beats", "worse", "no reference"


def _sel(method: str, pp: bool, pv: bool, visual: str = "none") -> dict[str, str]:
    return {"method": method, "pp": str(pp).lower(), "pv": str(pv).lower(), "visual": visual}


JBCVAE, TPP = _sel("joint_beta_cvae", True, True), _sel("trajectron_pp", True, True)
BETA, CVAE = _sel("beta_cvae", False, False), _sel("cvae", False, False)
JBCVAE_CL = _sel("joint_beta_cvae", True, True, "camera+lidar")
PV_METHODS = ("social_gan", "sophie", "trajectron_pp", "joint_beta_cvae")
PAPER_VISUAL = {"sophie": "scene"}  # the input of a method's paper rows when not none (SoPhie: its scene raster)


@dataclass(frozen=True)
class ClaimConfig:
    """params ``report.claims`` (+ ``evaluate.distance_bins_m``, ``seed``)."""

    metric: str  # compared metric, e.g. fde_3s_n20
    flat_max_rel_range: float  # nuScenes error-vs-distance is "flat" when (max - min) / mean <= this
    min_bin_targets: int  # a closest-approach bin enters the error-vs-distance claim with this many targets
    distance_bins_m: tuple[float, ...]  # closest-approach bin edges (the evaluate stage's)
    intervals: IntervalConfig


@dataclass
class Part:
    """One comparison of a claim."""

    label: str  # what is compared, e.g. "europvi: joint_beta_cvae vs trajectron_pp"
    statistic: str  # what the interval is of
    numbers: str  # the compared means
    interval: Interval
    claimed: str  # "negative" | "positive": the sign the claim predicts for the statistic
    groups: tuple[str, ...] = ()  # the evaluations compared (for the conditions a verdict rests on)

    @property
    def verdict(self) -> str:
        return self.interval.verdict(self.claimed)

    def line(self, rejected: bool | None = None) -> str:
        after = "" if rejected is None or self.verdict != FAILS or rejected else " (not after Holm over the claim's parts)"
        return f"{self.label}: {self.numbers}; {self.statistic} = {self.interval.text()} -> {self.verdict}{after}"


@dataclass
class Claim:
    key: str
    text: str
    parts: list[Part] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)  # runs not found
    notes: list[str] = field(default_factory=list)  # comparisons that could not be made, and why

    @property
    def rejected(self) -> list[bool]:
        """Per part: does not hold after Holm's correction over the claim's parts."""
        if not self.parts:
            return []
        return holm([(p.interval, p.claimed) for p in self.parts], self.parts[0].interval.confidence)

    @property
    def verdict(self) -> str:
        """``does not hold`` when a part does not hold after Holm over the parts (the chance of a
        false "does not hold" stays at (1 - c) / 2 for the claim, not once per part); ``holds`` when
        every part holds at (1 - c) / 2 (an intersection: no correction needed) and nothing is
        missing; ``not evaluated`` when runs are missing; else ``inconclusive``."""
        if any(self.rejected):
            return FAILS
        verdicts = [p.verdict for p in self.parts]
        if self.missing or not verdicts:
            return NOT_EVALUATED
        return HOLDS if all(v == HOLDS for v in verdicts) and not self.notes else INCONCLUSIVE

    @property
    def groups(self) -> list[str]:
        return list(dict.fromkeys(g for p in self.parts for g in p.groups))

    @property
    def details(self) -> list[str]:
        return [p.line(r) for p, r in zip(self.parts, self.rejected)] + self.notes

    def line(self) -> str:
        miss = f" (missing runs: {', '.join(self.missing)})" if self.missing else ""
        return f"{self.verdict}{miss}"


def _describe(sel: Mapping[str, str]) -> str:
    """The selection as a missing evaluation is named: tags, and the run where it names one (an ablation's
    tags equal its paper run's)."""
    run = f",run={sel['run']}" if "run" in sel else ""
    return f"{sel['method']}(pp={sel['pp']},pv={sel['pv']},visual={sel['visual']}{run})"


def _f(x: float) -> str:
    return "n/a" if math.isnan(x) else f"{x:.4f}"


class _Lookup:
    """Evaluations selected by tags (recording which were missing), their mean metric and
    per-target errors."""

    def __init__(self, long: pd.DataFrame, store: TargetStore, cfg: ClaimConfig):
        self.long, self.store, self.cfg, self.missing = long, store, cfg, []

    def group(self, experiment: str, dataset: str | None, sel: Mapping[str, str]) -> str | None:
        source = {"experiment": experiment, **({"dataset": dataset} if dataset else {})}
        gid = select_run(source_runs(self.long, source), sel, "claims")
        if gid is None:
            where = f"{experiment}:{dataset}" if dataset else experiment
            extra = f" trained on {sel['train_dataset']}" if "train_dataset" in sel else ""
            self.missing.append(f"{where}/{_describe(sel)}{extra}")
        return gid

    def mean(self, gid: str) -> float:
        rows = self.long[(self.long["group"] == gid) & (self.long["metric"] == METRIC_PREFIX + self.cfg.metric)]
        return float(rows["value"].iloc[0]) if len(rows) else math.nan

    def arms(self, population: str, groups: Mapping[str, str]) -> dict[str, Arm]:
        """Paired arms of ``groups`` ({arm name: group}) on the same targets of ``population``."""
        mats, table = self.store.paired(list(groups.values()), self.cfg.metric)
        clusters = cluster_codes(table)
        return {name: Arm(population, gid, m, clusters, seed_free=self.seed_free(gid))
                for (name, gid), m in zip(groups.items(), mats)}

    def interval(self, arms: Mapping[str, Arm], stat: Callable[[Mapping[str, np.ndarray]], np.ndarray], key: str) -> Interval:
        return interval(arms, stat, self.cfg.intervals, key)

    def seed_free(self, gid: str) -> bool:
        rows = self.long[self.long["group"] == gid]
        return bool(len(rows)) and str(rows["method"].iloc[0]) in BASELINES


def _difference(look: _Lookup, key: str, population: str, label: str, a: str, b: str, name_a: str, name_b: str,
                claimed: str = "negative") -> Part:
    """Part: mean(a) - mean(b) on the same targets."""
    arms = look.arms(population, {"a": a, "b": b})
    iv = look.interval(arms, lambda v: v["a"] - v["b"], f"{key}/{label}")
    m = look.cfg.metric
    return Part(label, f"{m}({name_a}) - {m}({name_b})", f"{_f(look.mean(a))} vs {_f(look.mean(b))}", iv, claimed, (a, b))


def _pairwise(key: str, text: str, long: pd.DataFrame, store: TargetStore, cfg: ClaimConfig,
              better: Mapping[str, str], worse: Mapping[str, str], datasets: Sequence[str]) -> Claim:
    look, claim = _Lookup(long, store, cfg), Claim(key, text)
    for ds in datasets:
        a, b = look.group(IN_DOMAIN, ds, better), look.group(IN_DOMAIN, ds, worse)
        if a and b:
            claim.parts.append(_difference(look, key, ds, f"{ds}: {_label(better)} vs {_label(worse)}", a, b,
                                           _label(better), _label(worse)))
    claim.missing = look.missing
    return claim


def _label(sel: Mapping[str, str]) -> str:
    flags = "".join(f"+{k}" for k in ("pp", "pv") if sel.get(k) == "true")
    visual = f"+{sel['visual']}" if sel.get("visual", "none") != "none" else ""
    return f"{sel['method']}{flags}{visual}"


PV_CLAIM = "pv_gain_larger_on_europvi"


def pv_gain(long: pd.DataFrame, store: TargetStore, cfg: ClaimConfig) -> Claim:
    claim = Claim(PV_CLAIM, "The P-V gain is larger on Euro-PVI than on nuScenes for every method "
                  "(relative gain (P-P - P-P+P-V) / P-P)")
    for method in PV_METHODS:
        look = _Lookup(long, store, cfg)
        visual = PAPER_VISUAL.get(method, "none")
        groups = {(ds, pv): look.group(IN_DOMAIN, ds, _sel(method, True, pv, visual)) for ds in (EUROPVI, NUSCENES)
                  for pv in (False, True)}
        claim.missing += look.missing
        if look.missing:
            continue
        arms = {}
        for ds in (EUROPVI, NUSCENES):
            arms.update({f"{ds}_{k}": v for k, v in look.arms(ds, {"pp": groups[(ds, False)], "pv": groups[(ds, True)]}).items()})

        def gain(v: Mapping[str, np.ndarray], ds: str) -> np.ndarray:
            return (v[f"{ds}_pp"] - v[f"{ds}_pv"]) / v[f"{ds}_pp"]

        iv = look.interval(arms, lambda v: gain(v, EUROPVI) - gain(v, NUSCENES), f"{claim.key}/{method}")
        means = {ds: (look.mean(groups[(ds, False)]), look.mean(groups[(ds, True)])) for ds in (EUROPVI, NUSCENES)}
        rel = {ds: (pp - pv) / pp for ds, (pp, pv) in means.items()}
        numbers = ", ".join(f"{ds} {_f(pp)} -> {_f(pv)} ({100 * rel[ds]:+.1f} %)" for ds, (pp, pv) in means.items())
        claim.parts.append(Part(method, "gain(europvi) - gain(nuscenes)", numbers, iv, "positive", tuple(groups.values())))
    return claim


def transfer(long: pd.DataFrame, store: TargetStore, cfg: ClaimConfig) -> Claim:
    claim = Claim("transfer_worse", "Training on nuScenes transfers worse to Euro-PVI than training on Euro-PVI "
                  "(both on the Euro-PVI test windows at 2 Hz, same observation)")
    look = _Lookup(long, store, cfg)
    for sel in (TPP, JBCVAE):
        home = look.group("transfer", EUROPVI_2HZ, {**sel, "train_dataset": EUROPVI_2HZ})
        moved = look.group("transfer", EUROPVI_2HZ, {**sel, "train_dataset": NUSCENES})
        if home and moved:
            claim.parts.append(_difference(look, claim.key, EUROPVI_2HZ, f"{_label(sel)} on europvi_2hz", home, moved,
                                           "trained on europvi_2hz", "trained on nuscenes"))
    claim.missing = look.missing
    return claim


def _bin_edges(label: str) -> float:
    m = CA_BIN.match(label)
    return -math.inf if m is None or m["lt"] else float(m["lo"] or m["ge"])


def error_vs_distance(long: pd.DataFrame, store: TargetStore, cfg: ClaimConfig) -> Claim:
    claim = Claim("error_vs_distance", "Error is highest at close approach on Euro-PVI and flat on nuScenes "
                  f"(flat: (max - min) / mean <= {cfg.flat_max_rel_range:g} over bins with >= {cfg.min_bin_targets} targets)")
    look = _Lookup(long, store, cfg)
    for sel in (JBCVAE, BETA):
        for ds in (EUROPVI, NUSCENES):
            gid = look.group(IN_DOMAIN, ds, sel)
            if gid is None:
                continue
            errors, targets = store.matrix(gid, cfg.metric)
            bins = [(label, mask) for label, mask in approach_bins(targets["closest_approach"].to_numpy(), cfg.distance_bins_m)
                    if label != "ca_unknown" and int(mask.sum()) >= cfg.min_bin_targets]
            bins.sort(key=lambda b: _bin_edges(b[0]))
            if len(bins) < 2:
                claim.notes.append(f"{ds} {sel['method']}: fewer than 2 populated bins")
                continue
            clusters = cluster_codes(targets)
            arms = {label: Arm(ds, gid, errors, clusters, mask) for label, mask in bins}
            names = [label for label, _ in bins]
            full = {k: float(a.errors[:, a.mask].mean()) for k, a in arms.items()}
            shown = ", ".join(f"{k.removeprefix('ca_')}: {_f(full[k])} (n={int(arms[k].mask.sum())})" for k in names)
            if ds == EUROPVI:
                iv = look.interval(arms, lambda v: v[names[0]] - np.max([v[k] for k in names[1:]], axis=0),
                                   f"{claim.key}/{ds}/{sel['method']}")
                claim.parts.append(Part(f"europvi {sel['method']}", "closest bin - max(other bins)", shown, iv, "positive",
                                        (gid,)))
            else:
                def flat(v: Mapping[str, np.ndarray]) -> np.ndarray:
                    stack = np.stack([v[k] for k in names])  # (bins, B)
                    return (stack.max(0) - stack.min(0)) / stack.mean(0) - cfg.flat_max_rel_range
                iv = look.interval(arms, flat, f"{claim.key}/{ds}/{sel['method']}")
                claim.parts.append(Part(f"nuscenes {sel['method']}",
                                        f"(max - min) / mean - {cfg.flat_max_rel_range:g}", shown, iv, "negative", (gid,)))
    claim.missing = look.missing
    return claim


def check_claims(long: pd.DataFrame, store: TargetStore, cfg: ClaimConfig) -> list[Claim]:
    """Every claim of the paper, in the order of the module docstring (``long``: seed-aggregated)."""
    both = (EUROPVI, NUSCENES)
    return [
        _pairwise("jbcvae_beats_tpp", "Joint-beta-cVAE beats Trajectron++ on both datasets", long, store, cfg,
                  JBCVAE, TPP, both),
        pv_gain(long, store, cfg),
        transfer(long, store, cfg),
        error_vs_distance(long, store, cfg),
        _pairwise("camera_lidar_helps", "Camera + lidar improve Joint-beta-cVAE (Euro-PVI)", long, store, cfg,
                  JBCVAE_CL, JBCVAE, (EUROPVI,)),
        _pairwise("beta_cvae_beats_cvae", "beta-cVAE beats cVAE on both datasets", long, store, cfg, BETA, CVAE, both),
    ]


@dataclass
class Sanity:
    """One learned evaluation against sampled constant velocity on the same test targets."""

    group: str
    experiment: str
    dataset: str  # evaluated on
    train_dataset: str
    run: str
    value: float
    reference: float  # cv_sampled
    interval: Interval | None  # of FDE(run) - FDE(cv_sampled)
    note: str = ""

    @property
    def verdict(self) -> str:
        if self.interval is None:
            return NO_REF
        v = self.interval.verdict("negative")
        return BEATS if v == HOLDS else WORSE if v == FAILS else INCONCLUSIVE


def sanity(long: pd.DataFrame, store: TargetStore, cfg: ClaimConfig) -> list[Sanity]:
    """A ``Sanity`` row for every evaluation of a learned method in ``long`` (seed-aggregated)."""
    look = _Lookup(long, store, cfg)
    runs = long.drop_duplicates("group")
    out = []
    for r in runs[~runs["method"].isin(BASELINES)].itertuples(index=False):
        refs = runs[(runs["method"] == SANITY_REF) & (runs["experiment"] == r.experiment) & (runs["dataset"] == r.dataset)]
        same = refs[refs["train_dataset"] == r.train_dataset]
        ref = (same if len(same) else refs)["group"].tolist()
        row = Sanity(r.group, r.experiment, r.dataset, r.train_dataset, r.run, look.mean(r.group), math.nan, None)
        if not ref:
            row.note = f"no {SANITY_REF} evaluation on {r.experiment}:{r.dataset}"
        else:
            row.reference = look.mean(ref[0])
            try:
                arms = look.arms(r.dataset, {"a": r.group, "b": ref[0]})
                row.interval = look.interval(arms, lambda v: v["a"] - v["b"], f"sanity/{r.group}")
            except ValueError as exc:  # e.g. not the same test targets
                row.note = str(exc)
        out.append(row)
    return out


def flagged(rows: Sequence[Sanity]) -> set[str]:
    """Groups of the learned evaluations that do not beat sampled constant velocity with the interval."""
    return {r.group for r in rows if r.verdict != BEATS}


def claims_config(params: Mapping[str, Any]) -> ClaimConfig:
    c = params["report"]["claims"]
    return ClaimConfig(metric=str(c["metric"]), flat_max_rel_range=float(c["flat_max_rel_range"]),
                       min_bin_targets=int(c["min_bin_targets"]),
                       distance_bins_m=tuple(float(e) for e in params["evaluate"]["distance_bins_m"]),
                       intervals=IntervalConfig(confidence=float(c["confidence"])))


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _interval_record(iv: Interval, verdict: str) -> dict[str, Any]:
    return {"estimate": _finite(iv.estimate), "lo": _finite(iv.lo), "hi": _finite(iv.hi), "verdict": verdict}


def claims_record(claims: Sequence[Claim], rows: Sequence[Sanity], nll: Sequence[NllRow] = ()) -> dict[str, Any]:
    """The report's verdicts, estimates and interval bounds as JSON (``reports/tables/claims.json``;
    the regression check's ``report`` section); an unbounded or non-finite bound is null."""
    out: dict[str, Any] = {"claims": {}, "sanity": {}, "nll": {}}
    for r in nll:
        if r.interval is not None:
            out["nll"][f"{r.group}/{r.metric}"] = {**_interval_record(r.interval, ""), "n_targets": r.n_targets}
    for c in claims:
        parts = {p.label: {**_interval_record(p.interval, p.verdict), "holm_rejected": r}
                 for p, r in zip(c.parts, c.rejected)}
        out["claims"][c.key] = {"verdict": c.verdict, "missing": len(c.missing), "parts": parts}
    for r in rows:
        out["sanity"][r.group] = ({"verdict": r.verdict} if r.interval is None else _interval_record(r.interval, r.verdict))
    return out


@dataclass
class NllRow:
    """One evaluation's KDE NLL at one horizon: its mean over seeds with the report's interval."""

    group: str
    dataset: str  # evaluated on
    metric: str  # e.g. nll_3s
    value: float  # mean over seeds and the NLL targets
    interval: Interval | None
    n_targets: int  # targets with a finite NLL in every seed
    note: str = ""


def nll_rows(long: pd.DataFrame, store: TargetStore, cfg: ClaimConfig, metric: str) -> list[NllRow]:
    """``NllRow`` of every in-domain evaluation in ``long`` (seed-aggregated) from its per-target
    parquet: the interval of a single mean (seeds and test sequences as for the claims)."""
    look = _Lookup(long, store, cfg)
    out = []
    for r in long[long["experiment"] == IN_DOMAIN].drop_duplicates("group").itertuples(index=False):
        try:
            errors, targets = store.matrix(r.group, metric)
        except (ValueError, FileNotFoundError) as exc:
            out.append(NllRow(r.group, r.dataset, metric, math.nan, None, 0, f"no per-target {metric} ({exc})"))
            continue
        finite = np.isfinite(errors)
        keep = finite.all(axis=0)
        note = ""
        if (finite.any(axis=0) & ~keep).any():
            note = f"{int((finite.any(axis=0) & ~keep).sum())} targets have {metric} in some seeds only (left out)"
        if not keep.any():
            out.append(NllRow(r.group, r.dataset, metric, math.nan, None, 0, note or f"no finite per-target {metric}"))
            continue
        arm = Arm(r.dataset, r.group, errors[:, keep], cluster_codes(targets[keep]), seed_free=look.seed_free(r.group))
        iv = interval({"a": arm}, lambda v: v["a"], cfg.intervals, f"nll/{r.group}/{metric}")
        out.append(NllRow(r.group, r.dataset, metric, iv.estimate, iv, int(keep.sum()), note))
    return out
