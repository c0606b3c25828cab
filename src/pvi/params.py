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


def params_hash(obj: Any) -> str:
    """A short stable hash of a JSON-able params subtree (key order does not matter)."""
    blob = json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:16]
