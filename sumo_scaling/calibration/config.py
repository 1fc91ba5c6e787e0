"""Parameters of a calibration, with the paper's defaults; checked once at the boundary."""

from __future__ import annotations

import numbers
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields, replace

import numpy as np

from ..core.cluster import check_address
from ..core.errors import InputError
from ..core.placement import PlacementOptions
from ..core.trips import TripFilter
from ..core.zone_placement import ZONE_PLACEMENTS
from .periods import validate_period
from .rsm import RsmOptions
from .solvers import DEFAULT_SOLVER, SOLVERS

METHODS = ("mfm", "ssm", "asm", "rsm")


@dataclass(frozen=True)
class CalibrationConfig:
    """Parameters of a calibration (defaults: the paper's).

    ``period_min``: ΔT_scale; ``cell_m``: Δs_cell of the fill (and of RSM's prior);
    ``min_speed_kmh``: S_min; ``folds``: held-out folds per period (0: none); ``pool``: days
    folded onto one (``none``, ``weekdays``, ``all``); ``jobs``: processes that place trips and
    fit (0: one per core); ``solvers``: method -> solver, others by :data:`DEFAULT_SOLVER`;
    ``cluster``: a Dask scheduler's ``tcp://HOST:PORT`` or ``local:N`` to place and fit on
    (``""``: local processes, as ``jobs`` says); ``zone_times``: write zone-to-zone times for
    trips with coordinates too (zone-level trips always get them).
    """

    methods: tuple[str, ...] = METHODS
    period_min: float = 30.0
    cell_m: float = 1000.0
    min_speed_kmh: float = 1.609
    folds: int = 5
    pool: str = "none"
    seed: int = 0
    jobs: int = 0
    solvers: Mapping[str, str] = field(default_factory=dict)
    cluster: str = ""
    zone_times: bool = False
    placement: PlacementOptions = PlacementOptions()
    rsm: RsmOptions = RsmOptions()
    trip_filter: TripFilter = TripFilter()

    def solver(self, method: str) -> str:
        return self.solvers.get(method, DEFAULT_SOLVER[method])

    def validated(self) -> CalibrationConfig:
        """Check every parameter; raises InputError naming the bad one (RSM's as ``rsm_*``)."""
        for obj, prefix in ((self, ""), (self.placement, ""), (self.rsm, "rsm_")):
            _check_numbers(obj, prefix)
        methods = tuple(m.strip().lower() for m in self.methods if m.strip())
        bad = [m for m in methods if m not in METHODS]
        if bad or not methods:
            raise InputError(
                f"unknown method(s) {bad or methods}: choose from {', '.join(METHODS)}"
            )
        validate_period(self.period_min, self.pool)
        for name, value in (
            ("cell_m", self.cell_m),
            ("min_speed_kmh", self.min_speed_kmh),
            ("match_radius_m", self.placement.match_radius_m),
            ("candidates", self.placement.candidates),
        ):
            if not value > 0:
                raise InputError(f"{name} must be positive, got {value}")
        if self.placement.zone_placement not in ZONE_PLACEMENTS:
            raise InputError(
                f"zone_placement must be one of {', '.join(ZONE_PLACEMENTS)}, got "
                f"{self.placement.zone_placement!r}"
            )
        for name in ("zone_points", "zone_routes"):
            if getattr(self.placement, name) < 1:
                raise InputError(f"{name} must be at least 1, got {getattr(self.placement, name)}")
        for name in ("zone_window_m", "zone_max_gap_m", "zone_draw_m"):
            if not getattr(self.placement, name) >= 0:
                raise InputError(
                    f"{name} must be non-negative, got {getattr(self.placement, name)}"
                )
        if self.jobs < 0:
            raise InputError(
                f"jobs must be 0 (one per core) or a number of processes, got {self.jobs}"
            )
        if self.folds < 0 or self.folds == 1:
            raise InputError(
                f"folds must be 0 (no held-out evaluation) or at least 2, got {self.folds}"
            )
        rsm = replace(
            self.rsm,
            strengths=tuple(self.rsm.strengths),
            huber_grid_s=tuple(self.rsm.huber_grid_s),
            smoothings=tuple(self.rsm.smoothings),
        )
        for name in ("strength", "smoothing"):  # λ and μ: a grid and a fixed value
            grid, fixed = getattr(rsm, f"{name}s"), getattr(rsm, name)
            values = list(grid) + ([] if fixed is None else [fixed])
            if not grid or not all(_positive(v) or v == 0 for v in values):
                raise InputError(f"RSM {name}s must be non-negative numbers, got {values}")
        positive_s = "RSM Huber deltas must be positive seconds (inf: squares)"
        if not rsm.huber_grid_s or not all(_positive(v) for v in rsm.huber_grid_s):
            raise InputError(f"{positive_s}: rsm_huber_grid_s got {list(rsm.huber_grid_s)}")
        if rsm.huber_s is not None and not _positive(rsm.huber_s):
            raise InputError(f"{positive_s}: rsm_huber_s got {rsm.huber_s}")
        rsm_rules = {
            "inner_folds": (rsm.inner_folds >= 2, "at least 2"),
            "inner_rounds": (rsm.inner_rounds >= 1, "at least 1"),
            "kappa": (rsm.kappa > 0, "positive"),
            "stop_errors": (rsm.stop_errors > 0, "positive (inf: the whole λ grid)"),
            "window_periods": (rsm.window_periods >= 1, "at least 1"),
        }
        for name, (ok, rule) in rsm_rules.items():
            if not ok:
                raise InputError(f"rsm_{name} must be {rule}, got {getattr(rsm, name)}")
        if self.cluster:
            check_address(self.cluster)
        for method, solver in self.solvers.items():
            if method not in SOLVERS or solver not in SOLVERS[method]:
                raise InputError(f"unknown solver {solver!r} for {method!r}: {SOLVERS}")
        return replace(self, methods=methods, rsm=rsm, solvers=dict(self.solvers))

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


def _positive(value) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool) and value > 0


def _check_numbers(obj, prefix: str) -> None:
    for f in fields(obj):
        value = getattr(obj, f.name)
        if f.type not in ("int", "float", "float | None") or value is None and "None" in f.type:
            continue
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise InputError(f"{prefix}{f.name} must be a number, got {value!r}")
        if f.type == "int" and value != int(value):
            raise InputError(f"{prefix}{f.name} must be a whole number, got {value!r}")
