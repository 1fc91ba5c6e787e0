"""The column layouts TLC has published its trip records in, recognised from a file's header.

Each layout maps the standard trip fields (``pickup_time``, ``dropoff_time``, ``distance_mi``
and either the four coordinates or the two taxi zones) to its column names. Names are matched
without case and surrounding spaces (2014's headers have a leading space, green 2015's
``Lpep_dropoff_datetime`` is capitalised).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from .errors import InputError

TIME_FIELDS = ("pickup_time", "dropoff_time")
COORDINATE_FIELDS = ("pickup_lon", "pickup_lat", "dropoff_lon", "dropoff_lat")
ZONE_FIELDS = ("pickup_zone", "dropoff_zone")
FIELDS = (*TIME_FIELDS, "distance_mi", *COORDINATE_FIELDS, *ZONE_FIELDS)


@dataclass(frozen=True)
class Layout:
    """A trip file layout: its name, what it is, and standard field -> column name."""

    name: str
    description: str
    columns: Mapping[str, str]

    @property
    def zones(self) -> bool:
        """Each end is a taxi zone, not a coordinate."""
        return "pickup_zone" in self.columns

    @property
    def has_distance(self) -> bool:
        return "distance_mi" in self.columns


def _coordinates(prefix: str, pickup: str, dropoff: str, distance: str) -> dict[str, str]:
    return {
        "pickup_time": f"{prefix}pickup_datetime",
        "dropoff_time": f"{prefix}dropoff_datetime",
        "distance_mi": distance,
        "pickup_lon": f"{pickup}longitude",
        "pickup_lat": f"{pickup}latitude",
        "dropoff_lon": f"{dropoff}longitude",
        "dropoff_lat": f"{dropoff}latitude",
    }


def _zones(prefix: str, distance: str | None, zone: str = "LocationID") -> dict[str, str]:
    out = {
        "pickup_time": f"{prefix}pickup_datetime",
        "dropoff_time": f"{prefix}dropoff_datetime",
        "pickup_zone": f"PU{zone}",
        "dropoff_zone": f"DO{zone}",
    }
    return out if distance is None else {**out, "distance_mi": distance}


#: Every layout, most specific first (the first whose columns a header holds is taken).
LAYOUTS: tuple[Layout, ...] = (
    Layout(
        "tlc-yellow-2015",
        "yellow taxis 2015 to 2016-06: tpep_ times, coordinates",
        _coordinates("tpep_", "pickup_", "dropoff_", "trip_distance"),
    ),
    Layout(
        "tlc-green-2013",
        "green taxis 2013-08 to 2016-06: lpep_ times, coordinates",
        _coordinates("lpep_", "pickup_", "dropoff_", "trip_distance"),
    ),
    Layout(
        "tlc-yellow-zones",
        "yellow taxis since 2016-07: tpep_ times, taxi zones PULocationID/DOLocationID",
        _zones("tpep_", "trip_distance"),
    ),
    Layout(
        "tlc-green-zones",
        "green taxis since 2016-07: lpep_ times, taxi zones PULocationID/DOLocationID",
        _zones("lpep_", "trip_distance"),
    ),
    Layout(
        "tlc-fhvhv",
        "high-volume for-hire vehicles (Uber, Lyft) since 2019-02: taxi zones, trip_miles",
        _zones("", "trip_miles"),
    ),
    Layout(
        "tlc-yellow-2010",
        "yellow taxis 2010 to 2014: pickup_datetime, coordinates",
        _coordinates("", "pickup_", "dropoff_", "trip_distance"),
    ),
    Layout(
        "tlc-yellow-2009",
        "yellow taxis 2009: Trip_Pickup_DateTime, Start_Lon/End_Lon",
        {
            "pickup_time": "Trip_Pickup_DateTime",
            "dropoff_time": "Trip_Dropoff_DateTime",
            "distance_mi": "Trip_Distance",
            "pickup_lon": "Start_Lon",
            "pickup_lat": "Start_Lat",
            "dropoff_lon": "End_Lon",
            "dropoff_lat": "End_Lat",
        },
    ),
    Layout(
        "tlc-fhv",
        "for-hire vehicles since 2015: taxi zones, no distance",
        _zones("", None, zone="locationID"),
    ),
)

#: The layout of the 2016 yellow-taxi files (the coordinate era's last).
TLC_2016_COLUMNS: dict[str, str] = dict(LAYOUTS[0].columns)


def _key(name: str) -> str:
    return name.strip().lower()


def detect_layout(header: Sequence[str], columns: Mapping[str, str] | None = None) -> Layout | None:
    """The first layout of :data:`LAYOUTS` whose every column the header holds, once the
    ``columns`` named by the user (field -> column) replace the layout's own; else None."""
    for layout in LAYOUTS:
        if not _missing(layout, header, columns):
            return layout
    return None


def _missing(
    layout: Layout, header: Sequence[str], columns: Mapping[str, str] | None = None
) -> list[str]:
    """The columns of ``layout`` (``columns`` replacing its own) that ``header`` lacks."""
    have = {_key(c) for c in header}
    named = {f: c for f, c in (columns or {}).items() if f in layout.columns}
    return [c for c in {**layout.columns, **named}.values() if _key(c) not in have]


def resolve_layout(
    path: object, header: Sequence[str], columns: Mapping[str, str] | None = None
) -> tuple[Layout, dict[str, str]]:
    """The layout of a file and standard field -> the header's own column name.

    ``columns`` (field -> column) overrides the detected layout's names, or, where no layout
    fits, stands alone (named ``custom``). Raises InputError naming the file and what was
    expected where the fields do not make a trip (times, and coordinates or zones) or a named
    column is not in the header.
    """
    columns = dict(columns or {})
    unknown = set(columns) - set(FIELDS)
    if unknown:
        raise InputError(f"unknown trip field(s) {sorted(unknown)}; fields are {list(FIELDS)}")
    detected = detect_layout(header, columns)
    if detected is None and not columns:
        closest = min(LAYOUTS, key=lambda la: len(_missing(la, header)))
        raise InputError(
            f"{path}: missing column(s) {_missing(closest, header)} of the closest TLC trip "
            f"layout, {closest.name} ({closest.description}); the header has {list(header)}; "
            "name the columns of another layout with --columns FIELD=COLUMN,..."
        )
    mapping = dict(detected.columns) if detected else {}
    mapping.update(columns)
    if columns:
        named_zones = any(f in columns for f in ZONE_FIELDS)
        named_coords = any(f in columns for f in COORDINATE_FIELDS)
        other_end = COORDINATE_FIELDS if named_zones and not named_coords else ZONE_FIELDS
        if named_zones or named_coords:
            for f in other_end:
                mapping.pop(f, None)
        name = f"{detected.name}+columns" if detected else "custom"
        layout = Layout(name, "columns named by the user", mapping)
    else:
        layout = detected
    missing = [f for f in TIME_FIELDS if f not in mapping]
    ends = ZONE_FIELDS if layout.zones else COORDINATE_FIELDS
    missing += [f for f in ends if f not in mapping]
    if not layout.zones and "distance_mi" not in mapping:
        missing.append("distance_mi")
    if missing:
        raise InputError(
            f"{path}: no column for trip field(s) {missing}; name them with --columns "
            f"FIELD=COLUMN,... (a trip needs {', '.join(TIME_FIELDS)}, distance_mi and either "
            f"{', '.join(COORDINATE_FIELDS)} or {', '.join(ZONE_FIELDS)})"
        )
    by_key = {_key(c): c for c in header}
    absent = sorted({c for c in mapping.values() if _key(c) not in by_key})
    if absent:
        raise InputError(f"{path}: missing column(s) {absent}; it has {list(header)}")
    return layout, {f: by_key[_key(c)] for f, c in mapping.items()}
