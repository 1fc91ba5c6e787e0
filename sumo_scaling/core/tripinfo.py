"""SUMO's tripinfo and statistics outputs, streamed with sumolib."""

from __future__ import annotations

from pathlib import Path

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
    for el in sumoxml.parse(str(path), ["tripinfo", "personinfo"]):
        if el.name == "tripinfo":
            taxi = el.taxi[0] if el.hasChild("taxi") else None
            vehicles.append(
                (
                    el.id,
                    float(el.arrival),
                    float(el.duration),
                    float(el.waitingTime),
                    float(el.routeLength),
                    int(taxi.customers) if taxi is not None else 0,
                    float(taxi.occupiedDistance) if taxi is not None else 0.0,
                )
            )
        elif el.hasChild("ride"):
            ride = el.ride[0]
            rides.append(
                (
                    el.id,
                    float(el.depart),
                    ride.vehicle,
                    float(ride.waitingTime),
                    float(ride.depart),
                    float(ride.arrival),
                    float(ride.routeLength),
                )
            )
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
