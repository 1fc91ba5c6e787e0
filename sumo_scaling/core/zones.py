"""Zone maps such as TLC's taxi zones: one polygon (or several) per integer zone ID, in lon/lat.

Read from GeoJSON (each Feature a zone, its ID a property) or from an ESRI shapefile, alone or
in a zip as TLC publishes it, reprojected to WGS84 by its ``.prj``. Features that share an ID
make one zone.
"""

from __future__ import annotations

import json
import struct
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InputError, require_file
from .geojson import inside_rings, rings_of

#: TLC's taxi zone map, shipped with the package (263 zones, WGS84).
TLC_ZONES = Path(__file__).resolve().with_name("taxi_zones.geojson")
ID_PROPERTY = "LocationID"
#: TLC's zone ID of a place in no zone ("Unknown").
UNKNOWN_ZONE = 264


@dataclass(frozen=True)
class ZoneMap:
    """Zones by integer ID: ``rings[i]`` are the lon/lat rings of zone ``ids[i]`` (IDs ascending);
    ``merged`` lists IDs that several features carried (their polygons joined)."""

    path: str
    ids: np.ndarray
    rings: tuple[tuple[np.ndarray, ...], ...]
    merged: tuple[int, ...] = ()

    def __len__(self) -> int:
        return len(self.ids)

    def zone_of(self, lon: np.ndarray, lat: np.ndarray) -> np.ndarray:
        """The ID of the zone each point lies in (the first by ID where zones overlap; -1 in
        none)."""
        lon, lat = np.asarray(lon, float), np.asarray(lat, float)
        out = np.full(len(lon), -1, np.int64)
        for zone_id, rings in zip(self.ids, self.rings):
            free = np.flatnonzero(out < 0)
            if len(free) == 0:
                break
            box = _in_box(rings, lon[free], lat[free])
            hit = free[box][inside_rings(rings, lon[free[box]], lat[free[box]])]
            out[hit] = zone_id
        return out

    def index(self, zone_ids: np.ndarray) -> np.ndarray:
        """Row of each zone ID in :attr:`ids` (-1: not a zone of this map)."""
        zone_ids = np.asarray(zone_ids, np.int64)
        pos = np.clip(np.searchsorted(self.ids, zone_ids), 0, max(len(self.ids) - 1, 0))
        found = len(self.ids) > 0 and (self.ids[pos] == zone_ids)
        return np.where(found, pos, -1)


def _in_box(rings, lon, lat) -> np.ndarray:
    lo = np.min([r.min(axis=0) for r in rings], axis=0)
    hi = np.max([r.max(axis=0) for r in rings], axis=0)
    return (lon >= lo[0]) & (lon <= hi[0]) & (lat >= lo[1]) & (lat <= hi[1])


def load_zone_map(path: str | Path, id_property: str = ID_PROPERTY) -> ZoneMap:
    """Read a zone map from GeoJSON (``.geojson``/``.json``) or a shapefile (``.shp`` beside its
    ``.dbf``, or a ``.zip`` holding them).

    Raises InputError naming the file where it is neither, holds no polygons, lacks the ID
    property on a feature, or has an ID that is not an integer.
    """
    path = require_file(path, "zone file")
    name = path.name.lower()
    if name.endswith((".geojson", ".json")):
        features = _geojson_features(path)
    elif name.endswith(".zip"):
        features = _shapefile_zip(path)
    elif name.endswith(".shp"):
        features = _shapefile(path, *(_sibling(path, ext) for ext in (".dbf", ".prj")))
    else:
        raise InputError(
            f"{path}: a zone file must be GeoJSON (.geojson, .json) or a shapefile (.shp, or a "
            ".zip holding one)"
        )
    by_id: dict[int, list[np.ndarray]] = {}
    count: dict[int, int] = {}
    for k, (props, rings) in enumerate(features):
        if not rings:
            continue
        if id_property not in props:
            raise InputError(
                f"{path}: feature {k} has no property {id_property!r} (it has "
                f"{sorted(props)}); name the zone ID property with --zone-id-property"
            )
        zone_id = _integer_id(props[id_property])
        if zone_id is None:
            raise InputError(
                f"{path}: feature {k}'s {id_property} is {props[id_property]!r}, not an integer"
            )
        by_id.setdefault(zone_id, []).extend(rings)
        count[zone_id] = count.get(zone_id, 0) + 1
    if not by_id:
        raise InputError(f"{path} holds no Polygon or MultiPolygon")
    ids = np.array(sorted(by_id), np.int64)
    rings = tuple(tuple(by_id[int(i)]) for i in ids)
    merged = tuple(int(i) for i in ids if count[int(i)] > 1)
    return ZoneMap(str(path), ids, rings, merged)


def as_zone_map(zones: ZoneMap | str | Path | None) -> ZoneMap:
    """A zone map, read from its file where ``zones`` is one; None: TLC's taxi zones."""
    return zones if isinstance(zones, ZoneMap) else load_zone_map(zones or TLC_ZONES)


def _integer_id(value) -> int | None:
    if isinstance(value, bool):
        return None
    try:
        number = float(value)
    except (TypeError, ValueError):
        return None
    return int(number) if np.isfinite(number) and number == int(number) else None


def _geojson_features(path: Path) -> list[tuple[dict, list[np.ndarray]]]:
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{path} is not valid GeoJSON: {exc}") from None
    if not isinstance(doc, dict) or doc.get("type") != "FeatureCollection":
        raise InputError(f"{path}: a zone file must be a GeoJSON FeatureCollection")
    out = []
    for k, feature in enumerate(doc.get("features") or []):
        try:
            rings = rings_of(feature)
        except (AttributeError, KeyError, TypeError, ValueError, IndexError) as exc:
            raise InputError(f"{path}: feature {k} has a malformed polygon ({exc})") from None
        props = feature.get("properties") if isinstance(feature, dict) else None
        out.append((props if isinstance(props, dict) else {}, rings))
    return out


def _sibling(path: Path, ext: str) -> bytes | None:
    for candidate in (path.with_suffix(ext), path.with_suffix(ext.upper())):
        if candidate.is_file():
            return candidate.read_bytes()
    return None


def _shapefile_zip(path: Path) -> list[tuple[dict, list[np.ndarray]]]:
    try:
        with zipfile.ZipFile(path) as zf:
            names = [n for n in zf.namelist() if "__MACOSX" not in n]
            shp = [n for n in names if n.lower().endswith(".shp")]
            if len(shp) != 1:
                raise InputError(f"{path}: expected one .shp in the zip, found {shp or 'none'}")
            stem = shp[0][:-4]

            def member(ext: str) -> bytes | None:
                hit = [n for n in names if n.lower() == (stem + ext).lower()]
                return zf.read(hit[0]) if hit else None

            return _shapefile(path, member(".dbf"), member(".prj"), zf.read(shp[0]))
    except zipfile.BadZipFile as exc:
        raise InputError(f"{path} is not a readable zip file: {exc}") from None


def _shapefile(
    path: Path, dbf: bytes | None, prj: bytes | None, shp: bytes | None = None
) -> list[tuple[dict, list[np.ndarray]]]:
    """Features of a shapefile: the ``.dbf`` records beside the polygon rings of the ``.shp``,
    reprojected to lon/lat by the ``.prj`` (lon/lat where there is none)."""
    if dbf is None:
        raise InputError(f"{path}: the shapefile has no .dbf (the zones' IDs)")
    try:
        shapes = _shp_polygons(path.read_bytes() if shp is None else shp)
        records = _dbf_records(dbf)
    except (struct.error, ValueError, IndexError) as exc:
        raise InputError(f"{path}: not a readable polygon shapefile ({exc})") from None
    if len(records) != len(shapes):
        raise InputError(f"{path}: {len(shapes)} shapes but {len(records)} .dbf records")
    if prj is not None:
        shapes = _to_lonlat(path, shapes, prj.decode("latin-1"))
    return list(zip(records, shapes))


def _shp_polygons(data: bytes) -> list[list[np.ndarray]]:
    """Rings of each record of a .shp of polygons (shape types 5, 15, 25), empty for null."""
    (code,) = struct.unpack(">i", data[:4])
    if code != 9994:
        raise ValueError("no shapefile header")
    (kind,) = struct.unpack("<i", data[32:36])
    if kind not in (5, 15, 25):
        raise ValueError(f"shape type {kind} is not a polygon")
    out, pos = [], 100
    while pos + 8 <= len(data):
        _, words = struct.unpack(">ii", data[pos : pos + 8])
        body = data[pos + 8 : pos + 8 + 2 * words]
        pos += 8 + 2 * words
        (shape,) = struct.unpack("<i", body[:4])
        if shape == 0:
            out.append([])
            continue
        n_parts, n_points = struct.unpack("<ii", body[36:44])
        parts = np.frombuffer(body, "<i4", n_parts, 44)
        xy = np.frombuffer(body, "<f8", 2 * n_points, 44 + 4 * n_parts).reshape(-1, 2)
        bounds = [*parts, n_points]
        out.append([xy[a:b].copy() for a, b in zip(bounds[:-1], bounds[1:]) if b > a])
    return out


def _dbf_records(data: bytes) -> list[dict]:
    n, header_len, record_len = struct.unpack("<IHH", data[4:12])
    fields, pos = [], 32
    while data[pos] != 0x0D:
        name = data[pos : pos + 11].split(b"\0")[0].decode("latin-1")
        fields.append((name, chr(data[pos + 11]), data[pos + 16]))
        pos += 32
    out = []
    for r in range(n):
        rec = data[header_len + r * record_len : header_len + (r + 1) * record_len]
        if rec[:1] == b"*":  # deleted
            continue
        values, at = {}, 1
        for name, kind, size in fields:
            text = rec[at : at + size].decode("latin-1").strip()
            at += size
            values[name] = _dbf_value(text, kind)
        out.append(values)
    return out


def _dbf_value(text: str, kind: str):
    if kind in "NF" and text:
        try:
            number = float(text)
        except ValueError:
            return text
        return int(number) if number == int(number) and "." not in text else number
    return text


def _to_lonlat(path: Path, shapes: list[list[np.ndarray]], wkt: str) -> list[list[np.ndarray]]:
    import pyproj

    try:
        crs = pyproj.CRS.from_wkt(wkt)
    except pyproj.exceptions.CRSError as exc:
        raise InputError(f"{path}: unreadable .prj ({exc})") from None
    if crs.is_geographic:
        return shapes
    to = pyproj.Transformer.from_crs(crs, "EPSG:4326", always_xy=True)
    out = []
    for rings in shapes:
        out.append([np.column_stack(to.transform(r[:, 0], r[:, 1])) for r in rings])
    return out


def zone_of_trips(zones: ZoneMap, lon: np.ndarray, lat: np.ndarray) -> np.ndarray:
    """:meth:`ZoneMap.zone_of` as TLC codes it: :data:`UNKNOWN_ZONE` where a point is in no
    zone."""
    found = zones.zone_of(lon, lat)
    return np.where(found >= 0, found, UNKNOWN_ZONE)


def zone_level_records(records, zones: ZoneMap):
    """The rows TLC publishes since 2016-07 for trip records of its 2016 coordinate layout:
    ``tpep_`` times and ``trip_distance`` as they are, each end's zone ID (``PULocationID``,
    ``DOLocationID``; :data:`UNKNOWN_ZONE` outside every zone), coordinates dropped."""
    import pandas as pd

    from .layouts import TLC_2016_COLUMNS as c

    out = pd.DataFrame(
        {
            "tpep_pickup_datetime": records[c["pickup_time"]],
            "tpep_dropoff_datetime": records[c["dropoff_time"]],
            "trip_distance": records[c["distance_mi"]],
        }
    )
    for end, column in (("pickup", "PULocationID"), ("dropoff", "DOLocationID")):
        lon = pd.to_numeric(records[c[f"{end}_lon"]], errors="coerce").to_numpy(float)
        lat = pd.to_numeric(records[c[f"{end}_lat"]], errors="coerce").to_numpy(float)
        out[column] = zone_of_trips(zones, np.nan_to_num(lon), np.nan_to_num(lat))
    return out


def describe(zones: ZoneMap) -> str:
    """One line on a zone map, for logs."""
    merged = ", ".join(map(str, zones.merged))
    joined = f" (IDs carried by several features, joined: {merged})" if merged else ""
    return f"{zones.path}: {len(zones)} zones{joined}"


def region_rings(path: str | Path, id_property: str = ID_PROPERTY) -> list[list[np.ndarray]]:
    """The rings of each region of a file of regions: every polygon Feature of a GeoJSON (no ID
    needed), or every zone of a shapefile (by ``id_property``)."""
    from .geojson import load_zones

    if Path(path).name.lower().endswith((".geojson", ".json")):
        return load_zones(path)
    return [list(r) for r in load_zone_map(path, id_property).rings]
