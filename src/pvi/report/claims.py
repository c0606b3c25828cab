"""The paper's claims, checked with our numbers (never a hard-coded verdict).

Every check reads the results long table (``pvi.report.results``), finds its runs by tags
(``pvi.report.paper.select_run``) and returns a ``Claim``: verdict ``holds``, ``does not hold`` or
``not evaluated`` (with the missing runs), and the numbers compared.  Lower is better for every
metric compared (``params report.claims.metric``, a ``test/`` metric without the prefix).

* ``jbcvae_beats_tpp``: Joint-beta-cVAE (P-P + P-V) < Trajectron++ (P-P + P-V) on every dataset.
* ``pv_gain_larger_on_europvi``: for every method run with P-P only and with P-P + P-V on both
  datasets, gain = metric(P-P) - metric(P-P + P-V) is larger on Euro-PVI than on nuScenes
  (methods without all four runs are listed as missing; none complete -> not evaluated).
* ``transfer_worse``: for Trajectron++ and Joint-beta-cVAE (P-P + P-V), the nuScenes-trained model
  evaluated on Euro-PVI (experiment ``transfer``) is worse than the Euro-PVI-trained one.
* ``error_vs_distance``: for Joint-beta-cVAE (P-P + P-V) and beta-cVAE, on Euro-PVI the closest
  populated closest-approach bin has the largest error; on nuScenes the error is flat: (max - min)
  / mean over populated bins <= ``flat_max_rel_range``.  A bin is populated with at least
  ``min_bin_targets`` targets.
* ``camera_lidar_helps``: Joint-beta-cVAE + camera + lidar < Joint-beta-cVAE (P-P + P-V) on Euro-PVI.
* ``beta_cvae_beats_cvae``: beta-cVAE < cVAE on every dataset.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import pandas as pd

from pvi.report.paper import METRIC_PREFIX, select_run, source_runs
from pvi.report.results import IN_DOMAIN

HOLDS, FAILS, NOT_EVALUATED = "holds", "does not hold", "not evaluated"
EUROPVI, NUSCENES = "europvi", "nuscenes"
CA_BIN = re.compile(r"^ca_(?:(?P<lo>[\d.]+)-(?P<hi>[\d.]+)m|ge(?P<ge>[\d.]+)m|lt(?P<lt>[\d.]+)m)$")


def _sel(method: str, pp: bool, pv: bool, visual: str = "none") -> dict[str, str]:
    return {"method": method, "pp": str(pp).lower(), "pv": str(pv).lower(), "visual": visual}


JBCVAE, TPP = _sel("joint_beta_cvae", True, True), _sel("trajectron_pp", True, True)
BETA, CVAE = _sel("beta_cvae", False, False), _sel("cvae", False, False)
JBCVAE_CL = _sel("joint_beta_cvae", True, True, "camera+lidar")
PV_METHODS = ("social_gan", "sophie", "trajectron_pp", "joint_beta_cvae")
PAPER_VISUAL = {"sophie": "scene"}  # the input of a method's paper rows when not none (SoPhie: its scene raster)


@dataclass
class Claim:
    key: str
    text: str
    verdict: str
    details: list[str] = field(default_factory=list)  # one line per comparison
    missing: list[str] = field(default_factory=list)  # runs not found

    def line(self) -> str:
        miss = f" (missing runs: {', '.join(self.missing)})" if self.missing else ""
        return f"{self.verdict}{miss}"


@dataclass(frozen=True)
class ClaimConfig:
    """params ``report.claims``."""

    metric: str  # compared metric, e.g. fde_3s_n20
    flat_max_rel_range: float  # nuScenes error-vs-distance is "flat" when (max - min) / mean <= this
    min_bin_targets: int  # a closest-approach bin enters the error-vs-distance claim with this many targets


def _describe(sel: Mapping[str, str]) -> str:
    return f"{sel['method']}(pp={sel['pp']},pv={sel['pv']},visual={sel['visual']})"


class _Lookup:
    """Metric values of the runs selected by tags, recording which were missing."""

    def __init__(self, long: pd.DataFrame, metric: str):
        self.long, self.metric, self.missing = long, metric, []

    def run_id(self, experiment: str, dataset: str | None, sel: Mapping[str, str]) -> str | None:
        source = {"experiment": experiment, **({"dataset": dataset} if dataset else {})}
        rid = select_run(source_runs(self.long, source), sel, "claims")
        if rid is None:
            where = f"{experiment}:{dataset}" if dataset else experiment
            self.missing.append(f"{where}/{_describe(sel)}")
        return rid

    def value(self, experiment: str, dataset: str | None, sel: Mapping[str, str], metric: str | None = None) -> float:
        rid = self.run_id(experiment, dataset, sel)
        if rid is None:
            return math.nan
        rows = self.long[(self.long["mlflow_run_id"] == rid) & (self.long["metric"] == METRIC_PREFIX + (metric or self.metric))]
        return float(rows["value"].iloc[0]) if len(rows) else math.nan


def _verdict(ok: Sequence[bool]) -> str:
    return NOT_EVALUATED if not ok else (HOLDS if all(ok) else FAILS)


def _f(x: float) -> str:
    return "n/a" if math.isnan(x) else f"{x:.4f}"


def _less(name_a: str, a: float, name_b: str, b: float, ok: list[bool], details: list[str]) -> None:
    """Compare a < b when both exist: append the verdict and a detail line."""
    if math.isnan(a) or math.isnan(b):
        return
    ok.append(a < b)
    details.append(f"{name_a} {_f(a)} {'<' if a < b else '>='} {name_b} {_f(b)}")


def _pairwise(key: str, text: str, long: pd.DataFrame, metric: str, better: Mapping[str, str],
              worse: Mapping[str, str], datasets: Sequence[str]) -> Claim:
    look, ok, details = _Lookup(long, metric), [], []
    for ds in datasets:
        a, b = look.value(IN_DOMAIN, ds, better), look.value(IN_DOMAIN, ds, worse)
        _less(f"{ds} {better['method']}", a, f"{worse['method']}", b, ok, details)
    verdict = NOT_EVALUATED if look.missing else _verdict(ok)
    return Claim(key, text, verdict, details, look.missing)


def pv_gain(long: pd.DataFrame, metric: str) -> Claim:
    text = "The P-V gain is larger on Euro-PVI than on nuScenes for every method"
    ok, details, missing = [], [], []
    for method in PV_METHODS:
        look = _Lookup(long, metric)
        gains = {}
        for ds in (EUROPVI, NUSCENES):
            visual = PAPER_VISUAL.get(method, "none")
            pp = look.value(IN_DOMAIN, ds, _sel(method, True, False, visual))
            pppv = look.value(IN_DOMAIN, ds, _sel(method, True, True, visual))
            gains[ds] = pp - pppv
        missing += look.missing
        if look.missing or any(math.isnan(g) for g in gains.values()):
            continue
        ok.append(gains[EUROPVI] > gains[NUSCENES])
        details.append(f"{method}: gain europvi {_f(gains[EUROPVI])} {'>' if ok[-1] else '<='} nuscenes {_f(gains[NUSCENES])}")
    return Claim("pv_gain_larger_on_europvi", text, _verdict(ok), details, missing)


def transfer(long: pd.DataFrame, metric: str) -> Claim:
    text = "Training on nuScenes transfers worse to Euro-PVI than training on Euro-PVI"
    look, ok, details = _Lookup(long, metric), [], []
    for sel in (TPP, JBCVAE):
        moved = look.value("transfer", None, {**sel, "train_dataset": NUSCENES})
        home = look.value(IN_DOMAIN, EUROPVI, sel)
        _less(f"{sel['method']} trained on europvi", home, "trained on nuscenes", moved, ok, details)
    verdict = NOT_EVALUATED if look.missing else _verdict(ok)
    return Claim("transfer_worse", text, verdict, details, look.missing)


def ca_bins(long: pd.DataFrame, run_id: str, metric: str, min_targets: int) -> list[tuple[float, float, int]]:
    """(bin lower edge, metric, n_targets) of the populated closest-approach bins of a run, by distance."""
    vals = long[long["mlflow_run_id"] == run_id].set_index("metric")["value"]
    out = []
    for name, value in vals.items():
        parts = name.removeprefix(METRIC_PREFIX).split("/")
        if len(parts) != 2 or parts[1] != metric or not (m := CA_BIN.match(parts[0])):
            continue
        lo = float(m["lo"] or m["ge"] or 0.0) if not m["lt"] else -math.inf
        n = int(vals.get(f"{METRIC_PREFIX}{parts[0]}/n_targets", 0))
        if n >= min_targets:
            out.append((lo, float(value), n))
    return sorted(out)


def error_vs_distance(long: pd.DataFrame, cfg: ClaimConfig) -> Claim:
    text = ("Error is highest at close approach on Euro-PVI and flat on nuScenes "
            f"(flat: (max - min) / mean <= {cfg.flat_max_rel_range:g} over bins with >= {cfg.min_bin_targets} targets)")
    look, ok, details = _Lookup(long, cfg.metric), [], []
    for sel in (JBCVAE, BETA):
        for ds in (EUROPVI, NUSCENES):
            rid = look.run_id(IN_DOMAIN, ds, sel)
            if rid is None:
                continue
            bins = ca_bins(long, rid, cfg.metric, cfg.min_bin_targets)
            if len(bins) < 2:
                details.append(f"{ds} {sel['method']}: fewer than 2 populated bins")
                continue
            errs = [e for _, e, _ in bins]
            shown = ", ".join(f"{lo:g}m: {_f(e)} (n={n})" for lo, e, n in bins)
            if ds == EUROPVI:
                ok.append(errs[0] >= max(errs))
                details.append(f"europvi {sel['method']}: closest bin {'is' if ok[-1] else 'is not'} the maximum [{shown}]")
            else:
                rel = (max(errs) - min(errs)) / (sum(errs) / len(errs))
                ok.append(rel <= cfg.flat_max_rel_range)
                details.append(f"nuscenes {sel['method']}: relative range {rel:.3f} {'<=' if ok[-1] else '>'} "
                               f"{cfg.flat_max_rel_range:g} [{shown}]")
    verdict = NOT_EVALUATED if look.missing or len(ok) < 4 else _verdict(ok)
    return Claim("error_vs_distance", text, verdict, details, look.missing)


def check_claims(long: pd.DataFrame, cfg: ClaimConfig) -> list[Claim]:
    """Every claim of the paper, in the order of the module docstring."""
    m = cfg.metric
    both = (EUROPVI, NUSCENES)
    return [
        _pairwise("jbcvae_beats_tpp", "Joint-beta-cVAE beats Trajectron++ on both datasets", long, m, JBCVAE, TPP, both),
        pv_gain(long, m),
        transfer(long, m),
        error_vs_distance(long, cfg),
        _pairwise("camera_lidar_helps", "Camera + lidar improve Joint-beta-cVAE (Euro-PVI)", long, m, JBCVAE_CL, JBCVAE, (EUROPVI,)),
        _pairwise("beta_cvae_beats_cvae", "beta-cVAE beats cVAE on both datasets", long, m, BETA, CVAE, both),
    ]


def claims_config(params: Mapping[str, Any]) -> ClaimConfig:
    c = params["report"]["claims"]
    return ClaimConfig(metric=str(c["metric"]), flat_max_rel_range=float(c["flat_max_rel_range"]),
                       min_bin_targets=int(c["min_bin_targets"]))
