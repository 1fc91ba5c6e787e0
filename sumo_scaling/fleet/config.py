"""Parameters of a fleet run: the operator's and the simulation's, each setting defined once
(:mod:`sumo_scaling.core.settings`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.clock import DAY_S
from ..core.settings import SettingError, check_settings, setting
from ..core.zones import region_rings
from .signals import SIGNALS


@dataclass(frozen=True)
class OperatorParams:
    """The paper's operator (money in $, distances in km)."""

    batch_s: float = setting(30.0, "ΔT_batch, time between assignments", unit="s", low=1)
    max_wait_s: float = setting(
        360.0, "ΔT_max, a request not picked up within it is lost", unit="s", above=0
    )
    pickup_quantile: float = setting(
        0.95,
        "a pickup is planned only if it comes by its deadline even when it runs as late as "
        "this quantile of recent pickups (0: as if exact, as the paper's simulator)",
        low=0,
        below=1,
    )
    rebalance_s: float = setting(
        1800.0, "time between rebalancings of idle taxis", unit="s", above=0
    )
    fare_per_request: float = setting(0.5, "fare per served customer", unit="$")
    fare_per_km: float = setting(0.5, "fare per km with a customer", unit="$/km")
    cost_per_km: float = setting(0.25, "cost per km driven", unit="$/km")
    cost_per_vehicle_day: float = setting(25.0, "cost per vehicle and day", unit="$")

    def profit(self, served, occupied_km, driven_km, vehicle_days: float = 0.0):
        """ζ·served + f_D·km with customer − c_D·km driven − c_F·vehicle-days (the paper's)."""
        fares = self.fare_per_request * served + self.fare_per_km * occupied_km
        return fares - self.cost_per_km * driven_km - self.cost_per_vehicle_day * vehicle_days

    def pair_profit(self, od_m: np.ndarray, pickup_m: np.ndarray) -> np.ndarray:
        """What serving one request adds: ζ + f_D·d_od − c_D·(d_pickup + d_od)."""
        od_km, pickup_km = od_m / 1000.0, pickup_m / 1000.0
        return self.profit(1, od_km, pickup_km + od_km)


@dataclass(frozen=True)
class SimulationConfig:
    """Parameters of one fleet simulation (times in seconds from midnight of the simulated day).

    ``fleet``, ``begin_s``, ``end_s`` and ``speed_correction`` (the factor on every edge speed
    where no tuned driving times are given) are set per run by :mod:`sumo_scaling.run`.
    """

    fleet: int = 100
    begin_s: float = 0.0
    end_s: float = float(DAY_S)
    seed: int = setting(0, "SUMO's random seed, and that of the requests' placement")
    meso: bool = setting(True, "SUMO's mesoscopic model (false: microscopic)", negative="micro")
    meso_segment_m: float = setting(
        10.0,
        "meso's segment length (short, so that vehicles depart and arrive where they should)",
        unit="m",
        above=0,
    )
    signals: str = setting(
        "actuated",
        "micro's signal programs: actuated (the tuned default) or the network's fixed ones",
        choices=SIGNALS,
    )
    driver_sigma: float = setting(
        0.0,
        "Krauss's driver imperfection (0: no random slowing, which calibrated times do not hold)",
        low=0,
        high=1,
    )
    operator: OperatorParams = OperatorParams()
    cell_m: float = setting(1000.0, "side of the rebalancing regions", unit="m", above=0)
    zones: str = setting(
        "",
        "GeoJSON of the rebalancing regions, one per Feature (default: the trips' zone map "
        "where it is given, else cells of cell_m)",
        flag=None,
    )
    pickup_duration_s: float = setting(0.0, "time a pickup stop takes", unit="s", low=0)
    dropoff_duration_s: float = setting(0.0, "time a drop-off stop takes", unit="s", low=0)
    speed_correction: float = 1.0
    max_open_per_vehicle: int = setting(
        2, "requests a taxi may hold (one deferred while busy)", low=1
    )
    first_margin_s: float = setting(
        0.0,
        "how far ahead of its deadline a pickup is planned until the operator has seen enough "
        "pickups to learn that margin",
        unit="s",
        low=0,
    )
    drain_s: float = setting(
        1800.0, "time after the last request of a run whose end is not given", unit="s", low=0
    )

    def groups(self) -> tuple[tuple[object, str], ...]:
        """Its setting groups with their key prefixes."""
        return ((self, ""), (self.operator, ""))

    def validated(self) -> SimulationConfig:
        """Check every setting; raises :class:`SettingError` naming the bad one."""
        if int(self.fleet) != self.fleet or self.fleet < 1:
            raise SettingError("fleet", f"must be a positive whole number, got {self.fleet}")
        if not self.end_s > self.begin_s >= 0:
            raise SettingError(
                "end", f"must be after begin >= 0, got {self.begin_s} and {self.end_s}"
            )
        if not self.speed_correction > 0:
            raise SettingError("speed_correction", f"must be positive, got {self.speed_correction}")
        for obj, prefix in self.groups():
            check_settings(obj, prefix)
        if self.zones:
            region_rings(self.zones)  # a clear error now rather than once SUMO runs
        return self
