"""Profiles: named sets of params overrides (profiles/<name>.yaml, dotted keys).

    python -m pvi.profiles mini --set-args        # prints `-S key=value ...` for `dvc exp run`
    python -m pvi.profiles mini --write params.yaml  # merges the overrides into a params file

The default profile is params.yaml itself.  `--write` is what the integration test does in a
temporary copy of the repository; users run `make repro PROFILE=mini`, which leaves params.yaml
untouched (a DVC experiment).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import yaml

PROFILE_DIR = Path("profiles")


def load_profile(name: str, profile_dir: Path = PROFILE_DIR) -> dict[str, Any]:
    path = profile_dir / f"{name}.yaml"
    if not path.exists():
        known = sorted(p.stem for p in profile_dir.glob("*.yaml"))
        raise SystemExit(f"unknown profile {name!r}: no {path} (known: default, {', '.join(known)})")
    overrides = yaml.safe_load(path.read_text()) or {}
    if not isinstance(overrides, dict):
        raise SystemExit(f"{path}: expected a mapping of dotted keys to values")
    return overrides


def apply(params: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    """Set each dotted key of ``overrides`` in ``params`` (in place); the parent keys must exist."""
    for dotted, value in overrides.items():
        node = params
        *parents, leaf = dotted.split(".")
        for i, key in enumerate(parents):
            if not isinstance(node, dict) or key not in node:
                raise SystemExit(f"profile key {dotted!r}: {'.'.join(parents[:i + 1])} is not in params.yaml")
            node = node[key]
        node[leaf] = value
    return params


def set_args(overrides: dict[str, Any]) -> list[str]:
    """`-S key=value` arguments for `dvc exp run` (values in YAML/JSON flow syntax)."""
    out: list[str] = []
    for key, value in overrides.items():
        text = json.dumps(value, separators=(",", ":"))
        if any(c.isspace() for c in text):
            raise SystemExit(f"profile key {key!r}: values with whitespace cannot be passed to dvc exp run")
        out += ["-S", f"{key}={text}"]
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("profile")
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--set-args", action="store_true", help="print -S arguments for dvc exp run")
    g.add_argument("--write", metavar="PARAMS", help="merge the overrides into this params file")
    args = ap.parse_args(argv)
    if args.profile == "default":
        overrides: dict[str, Any] = {}
    else:
        overrides = load_profile(args.profile)
    if args.set_args:
        sys.stdout.write(" ".join(set_args(overrides)) + "\n")
        return
    path = Path(args.write)
    params = yaml.safe_load(path.read_text())
    apply(params, overrides)
    path.write_text(yaml.safe_dump(params, sort_keys=False))


if __name__ == "__main__":
    main()
