"""The regression comparison: a mini run's numbers against tests/regression/mini_baseline.json.

Baseline format (written by ``make baseline``)::

    {"metrics": {"<file under reports/metrics>:<key>": value, ...},   # e.g. "europvi/cv.json:test/fde_3s_n20"
     "stats":   {"<dotted key of reports/dataset_stats.json>": value, ...},
     "report":  {"<dotted key of reports/tables/claims.json>": value,    # verdicts, estimates, bounds
                 "dose_response.<dotted key of reports/tables/dose_response.json>": value, ...}}

Rules (tolerances.yaml): a metric fails when it moves EITHER way by more than max(abs, rel *
|baseline|): higher is a regression, lower is just as suspicious (a future-leak bug makes errors
drop), so an improvement beyond the tolerance must be made the baseline on purpose (``make
baseline``, ``REBASELINE``); counts (``*n_targets``) must be equal; a statistic fails when it moves
either way by more than its tolerance; a report value (a claim's or sanity row's estimate and
interval bounds) likewise, and its verdicts (strings) and unbounded bounds (null) must be equal; NaN
or infinite numbers fail wherever they are (``abs(nan - b) > tol`` would be False); a baseline key
the new run lacks fails; a new key the baseline lacks is listed (not a failure).
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import yaml

HERE = Path(__file__).resolve().parent
BASELINE = HERE / "mini_baseline.json"
TOLERANCES = HERE / "tolerances.yaml"
SECTIONS = ("metrics", "stats", "report")
REBASELINE = ("If the change is meant to move these numbers (a model, budget, simulator or metric change), "
              "rebaseline on purpose: run `make baseline`, read the diff it prints, and commit "
              "tests/regression/mini_baseline.json together with the change, saying why each number moved. "
              "A metric that improved without such a change is as suspicious as one that got worse "
              "(e.g. a future frame leaking into the inputs).")


def load_tolerances(path: Path = TOLERANCES) -> dict[str, Any]:
    return yaml.safe_load(path.read_text())


def allowed(base: float, tol: dict[str, float]) -> float:
    return max(float(tol["abs"]), float(tol["rel"]) * abs(base))


def compare(baseline: dict, new: dict, tol: dict) -> tuple[list[str], list[str]]:
    """(failures, notes): one line per failing metric/statistic/report value naming key, baseline, new
    value, direction and tolerance; notes list keys the baseline does not have."""
    failures: list[str] = []
    notes: list[str] = []
    count_suffix = tol["metrics"]["count_suffix"]
    for section in SECTIONS:
        base, cur, t = baseline.get(section, {}), new.get(section, {}), tol.get(section, tol["metrics"])
        for key in sorted(base):
            b = base[key]
            if key not in cur:
                failures.append(f"{section} {key}: in the baseline ({b}) but missing from the new run")
                continue
            v = cur[key]
            if not _is_number(b) or not _is_number(v):  # a verdict, a null (unbounded) bound: exactly equal
                if v != b or type(v) is not type(b):
                    failures.append(f"{section} {key}: baseline {b!r}, new {v!r} (must be equal)")
                continue
            if not (math.isfinite(b) and math.isfinite(v)):
                failures.append(f"{section} {key}: baseline {b}, new {v} (not a finite number: NaN or infinite values "
                                "fail, in the baseline too)")
                continue
            if section == "metrics" and key.endswith(count_suffix):
                if v != b:
                    failures.append(f"metric {key}: baseline {b}, new {v}, tolerance 0 (a count must not change)")
                continue
            a = allowed(b, t)
            if abs(v - b) <= a:
                continue
            if section == "metrics":
                how = f"worse by {v - b:.6g}" if v > b else f"better by {b - v:.6g}: an unexplained improvement"
                failures.append(f"metric {key}: baseline {b}, new {v} ({how}), "
                                f"tolerance {a:.6g} = max(abs {t['abs']}, rel {t['rel']} x |baseline|)")
            else:
                what = "statistic" if section == "stats" else "report"
                failures.append(f"{what} {key}: baseline {b}, new {v} (drift {v - b:+.6g}), "
                                f"tolerance {a:.6g} = max(abs {t['abs']}, rel {t['rel']} x |baseline|)")
        notes += [f"{section} {key}: new ({cur[key]}), not in the baseline" for key in sorted(set(cur) - set(base))]
    return failures, notes


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def diff_lines(old: dict, new: dict) -> list[str]:
    """Every key whose value differs between two baselines (added, removed, changed)."""
    lines = []
    for section in SECTIONS:
        a, b = old.get(section, {}), new.get(section, {})
        for key in sorted(set(a) | set(b)):
            if key not in b:
                lines.append(f"- {section} {key}: {a[key]}")
            elif key not in a:
                lines.append(f"+ {section} {key}: {b[key]}")
            elif a[key] != b[key]:
                lines.append(f"~ {section} {key}: {a[key]} -> {b[key]}")
    return lines


def write_baseline(snap: dict, path: Path = BASELINE) -> None:
    path.write_text(json.dumps(snap, indent=1, sort_keys=True) + "\n")
