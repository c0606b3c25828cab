"""The dose-response experiment (params ``dose``; REPORT.md "Dose-response: can the pipeline see P-V?").

The Euro-PVI simulator is run once per value of ``dose.gains`` of its ``ego_reaction_gain`` (0: the
pedestrians and bicyclists ignore the ego altogether; 1: the default profile; above: stronger
reactions), everything else as the default profile's Euro-PVI (with the dotted overrides of
``dose.simulate``, e.g. no camera / lidar files).  Per gain the stages are those of the in-domain
pipeline (simulate, ingest, extract, split, train, evaluate) on their own folders, plus the
simulator's counterfactual effect of the ego (``pvi.sim.counterfactual``: how far the ego moves the
agents, the dose actually given).  The report compares P-P with P-P+P-V per gain: the P-V gain at
gain 0 is what the ego tells a model besides interaction; the gain at g minus the gain at 0 is the
interaction part, which must grow with the measured effect.

Names (one place): the windows of gain g are the dataset ``europvi_g<g>`` (``dataset_name``), their
evaluations the experiment ``dose`` (reports/metrics/dose/<dataset>-<run>.json), the effect
reports/dose/effect_<dataset>.json.
"""
from __future__ import annotations

import copy
import math
from typing import Any, Mapping

from pvi.profiles import apply

EXPERIMENT = "dose"
DATASET = "europvi"  # the simulator whose gain is swept
GAIN_KEY = "social_force.ego_reaction_gain"  # under simulate.<dataset>


def gain_text(gain: float) -> str:
    """The gain as dvc.yaml renders it in paths (``1.0``, ``0.5``): Python's ``str`` of the float."""
    g = float(gain)
    if not math.isfinite(g) or g < 0:
        raise ValueError(f"params dose.gains: a gain must be a finite number >= 0, got {gain!r}")
    return str(g)


def dataset_name(gain: float) -> str:
    """``europvi_g<gain>``: the dataset tag / folder name of one gain's windows."""
    return f"{DATASET}_g{gain_text(gain)}"


def gain_of(dataset: str) -> float | None:
    """The gain of a ``dataset_name`` (None for any other name)."""
    prefix = f"{DATASET}_g"
    if not dataset.startswith(prefix):
        return None
    try:
        return float(dataset[len(prefix):])
    except ValueError:
        return None


def simulate_params(params: Mapping[str, Any], gain: float, section: str = "dose.simulate") -> dict[str, Any]:
    """A copy of ``params`` whose ``simulate.<DATASET>`` has the dotted overrides of ``section`` and
    the ego reaction gain ``gain``, and whose dataset source is ``simulated`` (the experiment is
    simulated whatever ``datasets.<DATASET>.source`` names)."""
    out = copy.deepcopy(dict(params))
    node: Any = out
    for key in section.split("."):
        if not isinstance(node, Mapping) or key not in node:
            raise ValueError(f"params.yaml: missing key {section} (the dose experiment's simulator overrides)")
        node = node[key]
    overrides = dict(node or {})
    prefix = f"simulate.{DATASET}."
    for key in overrides:  # a typo is an error, not a new key the simulator would reject less clearly
        leaf: Any = out.get("simulate", {}).get(DATASET, {})
        for part in key.split("."):
            if not isinstance(leaf, Mapping) or part not in leaf:
                raise ValueError(f"params {section}: key {key!r} is not in simulate.{DATASET}")
            leaf = leaf[part]
    try:
        apply(out, {prefix + k: v for k, v in overrides.items()})
        apply(out, {prefix + GAIN_KEY: float(gain_text(gain))})
    except SystemExit as exc:  # pvi.profiles reports an unknown key this way
        raise ValueError(f"params {section}: {exc}") from None
    out.setdefault("datasets", {}).setdefault(DATASET, {})["source"] = "simulated"
    return out
