"""Readers of the raw on-disk formats, one class per format behind ``common.Reader``.

``READERS`` maps a dataset format name to its reader class; ``build_reader(name, **options)`` makes
one from its options (params.yaml ``datasets.<name>`` + the shared ``ingest`` keys, ``SHARED_OPTIONS``).
"""
from __future__ import annotations

from dataclasses import fields

from pvi.formats.common import IngestError, Reader, Tables, read_tables, write_tables
from pvi.formats.ethucy import EthUcyReader
from pvi.formats.europvi import EuroPVIReader
from pvi.formats.nuscenes import NuScenesReader

READERS: dict[str, type[Reader]] = {
    EuroPVIReader.name: EuroPVIReader,
    NuScenesReader.name: NuScenesReader,
    EthUcyReader.name: EthUcyReader,
}


def build_reader(name: str, **options: object) -> Reader:
    """The reader of format ``name`` with ``options``; ``ValueError`` for an unknown format or
    unknown / missing options (exact names, no substring matching)."""
    if name not in READERS:
        raise ValueError(f"unknown dataset format {name!r}; known: {', '.join(sorted(READERS))}")
    cls = READERS[name]
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(options) - known)
    missing = sorted(known - set(options))
    if unknown or missing:
        raise ValueError(f"reader {name!r}: " + "; ".join(
            ([f"unknown option(s) {unknown}"] if unknown else [])
            + ([f"missing option(s) {missing}"] if missing else []))
            + f" (options: {sorted(known)})")
    return cls(**options)


__all__ = ["READERS", "build_reader", "IngestError", "Reader", "Tables", "read_tables",
           "write_tables", "EuroPVIReader", "NuScenesReader", "EthUcyReader"]
