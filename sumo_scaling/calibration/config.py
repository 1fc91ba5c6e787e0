"""Parameters of a calibration, with the paper's defaults; checked once at the boundary."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, replace

import numpy as np

from ..core.clock import POOLS
from ..core.cluster import check_address
from ..core.errors import InputError
from ..core.placement import PlacementOptions
from ..core.settings import SettingError, check_settings, setting
from ..core.trips import TripFilter
from .periods import validate_period
from .registry import DEFAULT_SOLVER, METHODS, SOLVERS
from .rsm import RsmOptions

#: What a held-out fit leaves out (``holdout``).
HOLDOUTS = ("folds", "days")


@dataclass(frozen=True)
class CalibrationConfig:
    """Parameters of a calibration (defaults: the paper's), each defined once with its help and
    bounds (:mod:`sumo_scaling.core.settings`); placement, RSM and cleaning in their own
    groups."""

    methods: tuple[str, ...] = setting(METHODS, "methods to fit", choices=METHODS)
    period_min: float = setting(
        30.0, "ΔT_scale, the length of a period (divides a day)", unit="min", above=0
    )
    cell_m: float = setting(
        1000.0, "Δs_cell, the grid cell side of the fill and of RSM's prior", unit="m", above=0
    )
    min_speed_kmh: float = setting(
        1.609, "S_min, the slowest an edge may be driven (1 mph)", unit="km/h", above=0
    )
    folds: int = setting(
        5, "held-out folds per period (0: no held-out evaluation)", low=0, rule="0 or at least 2"
    )
    pool: str = setting("none", "fold days onto one by time of day", choices=POOLS)
    holdout: str = setting(
        "folds",
        "what a held-out fit leaves out: a fold of each period's trips, or whole days of a "
        "pooled file (each fold a set of days: fitted on the other days, scored on these)",
        choices=HOLDOUTS,
    )
    seed: int = setting(0, "random seed of folds and zone placement")
    jobs: int = setting(
        0,
        "processes that place trips, fit, and run the fleet's simulations (0: one per core)",
        low=0,
        rule="0 or more",
    )
    solvers: Mapping[str, str] = setting(
        {},
        "METHOD=SOLVER pairs: ssm=clarabel|cvxpy|lsq, asm=highs|highs-ds|highs-ipm|cvxpy",
        flag="solver",
    )
    cluster: str = setting(
        "",
        "a Dask cluster to run on (placing, fitting, the fleet's runs): tcp://HOST:PORT of a "
        "running scheduler, or local:N worker processes (needs the cluster extra; empty: local "
        "processes, jobs)",
        key="cluster.address",
    )
    zone_times: bool = setting(
        False,
        "write zone_times_<method>.parquet for trips with coordinates too (zone-level trips "
        "always get them)",
    )
    baselines: bool = setting(
        True,
        "score the black-box baselines held out on the same folds: 15 nearest neighbours, and "
        "gradient boosting where scikit-learn is installed",
        negative="no-baselines",
    )
    placement: PlacementOptions = PlacementOptions()
    rsm: RsmOptions = RsmOptions()
    trip_filter: TripFilter = TripFilter()

    def solver(self, method: str) -> str:
        return self.solvers.get(method, DEFAULT_SOLVER[method])

    def groups(self) -> tuple[tuple[object, str], ...]:
        """Its setting groups with their key prefixes."""
        return ((self, ""), (self.placement, ""), (self.rsm, "rsm_"), (self.trip_filter, ""))

    def validated(self) -> CalibrationConfig:
        """Check every setting; raises :class:`SettingError` naming the bad one (RSM's as
        ``rsm_*``)."""
        words = self.methods.split(",") if isinstance(self.methods, str) else self.methods
        config = replace(
            self,
            methods=tuple(str(m).strip().lower() for m in words if str(m).strip()),
            rsm=replace(
                self.rsm,
                strengths=_tuple(self.rsm.strengths),
                huber_grid_s=_tuple(self.rsm.huber_grid_s),
                smoothings=_tuple(self.rsm.smoothings),
            ),
        )
        for obj, prefix in config.groups():
            check_settings(obj, prefix)
        try:
            validate_period(config.period_min, config.pool)
        except InputError:
            raise SettingError(
                "period_min", f"must divide a day (1440 min), got {config.period_min}"
            ) from None
        if config.folds == 1:
            raise SettingError("folds", "must be 0 (no held-out evaluation) or at least 2, got 1")
        if config.holdout == "days" and (config.pool == "none" or config.folds < 2):
            raise SettingError(
                "holdout",
                "days needs a pooled file (pool weekdays or all) and at least 2 folds, got pool "
                f"{config.pool} and {config.folds} folds",
            )
        if config.cluster:
            try:
                check_address(config.cluster)
            except InputError:
                rule = "tcp://HOST:PORT, HOST:PORT or local:N (N >= 1 workers)"
                raise SettingError("cluster", f"must be {rule}, got {config.cluster!r}") from None
        for method, solver in config.solvers.items():
            if method not in SOLVERS or solver not in SOLVERS[method]:
                raise SettingError(
                    "solvers", f"names no solver {solver!r} of {method!r}: {SOLVERS}"
                )
        return replace(config, solvers=dict(config.solvers))

    def as_dict(self) -> dict:
        """The parameters as plain values (``summary.json``), solvers filled in."""
        d = asdict(self)
        d["methods"] = list(self.methods)
        d["solvers"] = {m: self.solver(m) for m in self.methods}
        rsm = d["rsm"]
        rsm["huber_grid_s"] = [json_number(v) for v in rsm["huber_grid_s"]]
        rsm["huber_s"] = None if rsm["huber_s"] is None else json_number(rsm["huber_s"])
        return d


def json_number(value: float) -> float | str | None:
    """A number for JSON, which has no ∞ or NaN: ``"inf"`` (such as squares' δ), null (a fit
    that fell back to MFM), or the number."""
    if np.isnan(value):
        return None
    return "inf" if np.isinf(value) else float(value)


def _tuple(values):
    return tuple(values) if isinstance(values, (list, tuple)) else values
