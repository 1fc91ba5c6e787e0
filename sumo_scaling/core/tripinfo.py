"""SUMO's tripinfo and statistics outputs, streamed."""

from __future__ import annotations

from pathlib import Path
from xml.etree import ElementTree

import pandas as pd
from sumolib import xml as sumoxml

VEHICLE_COLUMNS = (
    "vehicle",
    "arrival_s",
    "duration_s",
    "waiting_s",
    "driven_m",
    "customers",
    "occupied_m",
)
RIDE_COLUMNS = (
    "person",
    "request_time_s",
    "vehicle",
    "wait_s",
    "pickup_s",
    "dropoff_s",
    "ride_m",
)


def empty_tripinfo() -> tuple[pd.DataFrame, pd.DataFrame]:
    """The tables of :func:`read_tripinfo` without rows."""
    return pd.DataFrame(columns=list(VEHICLE_COLUMNS)), pd.DataFrame(columns=list(RIDE_COLUMNS))


def read_tripinfo(path: str | Path) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Vehicles (arrival, duration, time standing, distance, and as taxis customers and
    occupied distance) and person rides of a ``--tripinfo-output`` file; unfinished ones have
    negative times."""
    vehicles, rides = [], []
    for _, el in ElementTree.iterparse(str(path)):
        if el.tag == "tripinfo":
            a, taxi = el.attrib, el.find("taxi")
            t = taxi.attrib if taxi is not None else {"customers": 0, "occupiedDistance": 0.0}
            vehicles.append(
                (
                    a["id"],
                    float(a["arrival"]),
                    float(a["duration"]),
                    float(a["waitingTime"]),
                    float(a["routeLength"]),
                    int(t["customers"]),
                    float(t["occupiedDistance"]),
                )
            )
            el.clear()
        elif el.tag == "personinfo":
            ride = el.find("ride")
            if ride is not None:
                r = ride.attrib
                rides.append(
                    (
                        el.attrib["id"],
                        float(el.attrib["depart"]),
                        r["vehicle"],
                        float(r["waitingTime"]),
                        float(r["depart"]),
                        float(r["arrival"]),
                        float(r["routeLength"]),
                    )
                )
            el.clear()
    return (
        pd.DataFrame(vehicles, columns=list(VEHICLE_COLUMNS)),
        pd.DataFrame(rides, columns=list(RIDE_COLUMNS)),
    )


def read_teleports(statistics: str | Path) -> int:
    """Teleports counted in a ``--statistic-output`` file (0 if there is none)."""
    if not Path(statistics).is_file():
        return 0
    for el in sumoxml.parse(str(statistics), ["teleports"]):
        return int(el.total)
    return 0
