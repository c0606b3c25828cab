"""Reading params.yaml: the one place every knob lives."""
from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import yaml

DEFAULT_PATH = Path("params.yaml")


def load_params(path: str | Path = DEFAULT_PATH) -> dict[str, Any]:
    """The parsed params.yaml (YAML aliases resolved)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: params file not found (run from the repository root)")
    with open(path) as f:
        params = yaml.safe_load(f)
    if not isinstance(params, dict):
        raise ValueError(f"{path}: expected a mapping at the top level")
    return params


def with_protocol(params: dict[str, Any], protocol: str | None) -> dict[str, Any]:
    """``params`` with its ``protocol`` replaced (a stage's ``--protocol``: the paper_protocol
    stages of dvc.yaml), or unchanged for None."""
    return {**params, "protocol": protocol} if protocol else params


def with_train_section(params: dict[str, Any], dotted: str | None) -> dict[str, Any]:
    """``params`` whose ``train`` is overridden by the mapping at the dotted key ``dotted`` (a stage's
    ``--train-section``, e.g. ``dose.train``: the dose stages' own seeds), or unchanged for None."""
    if not dotted:
        return params
    node: Any = params
    for key in dotted.split("."):
        if not isinstance(node, dict) or key not in node:
            raise KeyError(f"params.yaml: {dotted} missing (--train-section)")
        node = node[key]
    if not isinstance(node, dict):
        raise ValueError(f"params.yaml: {dotted} must be a mapping of train params, got {node!r}")
    unknown = sorted(set(node) - set(params.get("train") or {}))
    if unknown:
        raise ValueError(f"params.yaml: {dotted} overrides {', '.join(unknown)}, not keys of train")
    return {**params, "train": {**params["train"], **node}}


def params_hash(obj: Any) -> str:
    """A short stable hash of a JSON-able params subtree (key order does not matter)."""
    blob = json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:16]
