"""GeoJSON polygons (a boundary, rebalancing zones) and point-in-polygon tests in lon/lat."""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from .errors import InputError, require_file


def _polygons(path: str | Path, what: str) -> list[list[np.ndarray]]:
    """The rings of each top-level feature (or of the whole document) of a GeoJSON file."""
    path = require_file(path, what)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{path} is not valid GeoJSON: {exc}") from None
    try:
        is_collection = doc.get("type") == "FeatureCollection"
        parts = [rings_of(f) for f in (doc.get("features", []) if is_collection else [doc])]
    except (AttributeError, KeyError, TypeError, ValueError, IndexError) as exc:
        missing = "missing " if isinstance(exc, KeyError) else ""
        raise InputError(f"{path}: malformed GeoJSON polygon ({missing}{exc})") from None
    if not any(parts):
        raise InputError(f"{path} holds no Polygon or MultiPolygon")
    return parts


def rings_of(obj: Mapping) -> list[np.ndarray]:
    """Rings (lon/lat arrays) of the Polygons and MultiPolygons in a GeoJSON object."""
    kind = obj.get("type")
    if kind == "FeatureCollection":
        return [r for f in obj.get("features", []) for r in rings_of(f)]
    if kind == "Feature":
        return rings_of(obj.get("geometry") or {})
    if kind == "GeometryCollection":
        return [r for g in obj.get("geometries", []) for r in rings_of(g)]
    if kind == "Polygon":
        return [_ring(r) for r in obj["coordinates"]]
    if kind == "MultiPolygon":
        return [_ring(r) for poly in obj["coordinates"] for r in poly]
    return []


def _ring(coordinates) -> np.ndarray:
    ring = np.asarray(coordinates, float)
    if ring.ndim != 2 or ring.shape[1] < 2:
        raise ValueError(f"a ring must be a list of [lon, lat] positions, got shape {ring.shape}")
    return ring[:, :2]


def load_boundary(path: str | Path) -> list[np.ndarray]:
    """Rings (lon/lat arrays) of the Polygons and MultiPolygons in a GeoJSON file."""
    return [r for rings in _polygons(path, "boundary file") for r in rings]


def load_zones(path: str | Path) -> list[list[np.ndarray]]:
    """One list of rings per zone: each Feature (with a polygon) of a GeoJSON file is a zone."""
    return [rings for rings in _polygons(path, "zones file") if rings]


def inside_rings(rings: Sequence[np.ndarray], lon: np.ndarray, lat: np.ndarray) -> np.ndarray:
    """Even-odd point-in-polygon test over all rings (holes and islands alike).

    A horizontal ray from each point crosses a ring side whose latitude range ``[lo, hi)`` holds
    the point; with the points sorted by latitude those are one slice per side.
    """
    x, y = np.asarray(lon, float), np.asarray(lat, float)
    order = np.argsort(y, kind="stable")
    xs, ys = x[order], y[order]
    inside = np.zeros(len(x), bool)
    for ring in rings:
        x0, y0 = ring[:, 0], ring[:, 1]
        x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
        sides = np.flatnonzero(y0 != y1)
        lo = np.searchsorted(ys, np.minimum(y0, y1)[sides], side="left")
        hi = np.searchsorted(ys, np.maximum(y0, y1)[sides], side="left")
        for s, a, b in zip(sides, lo, hi):
            if a < b:
                t = (ys[a:b] - y0[s]) / (y1[s] - y0[s])
                inside[a:b] ^= xs[a:b] < x0[s] + t * (x1[s] - x0[s])
    out = np.empty(len(x), bool)
    out[order] = inside
    return out
