"""A run's results as written to its directory, read back with a typed ``load(dir)``: every
reader of ``summary.json`` or of a fleet run's files goes through these."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

from .errors import InputError
from .weights import weight_file_name


def _json(path: Path, what: str) -> dict:
    if not path.is_file():
        raise InputError(f"{path.parent} is not {what} (no {path.name})")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except ValueError as exc:
        raise InputError(f"{path} is not valid JSON: {exc}") from None


@dataclass(frozen=True)
class CalibrationResult:
    """A calibration's output directory: its ``summary.json`` and where its files are;
    ``calibration``: the in-memory result (:class:`~sumo_scaling.calibration.pipeline.Calibration`)
    of a run just made, for a notebook."""

    out_dir: Path
    summary: dict
    files: dict[str, Path] = field(default_factory=dict)
    calibration: Any = None

    @classmethod
    def load(cls, out_dir: str | Path) -> CalibrationResult:
        out = Path(out_dir)
        return cls(out, _json(out / "summary.json", "a calibration directory"))

    @property
    def methods(self) -> list[str]:
        return list(self.summary.get("methods", {}))

    @property
    def period_s(self) -> float:
        return 60.0 * float(self.summary["config"]["period_min"])

    @property
    def network_file(self) -> Path | None:
        net = self.summary.get("network")
        return Path(net) if net else None

    @property
    def trips_file(self) -> Path:
        return self.out_dir / "trips.parquet"

    def weight_file(self, method: str) -> Path:
        """The method's weight file; InputError if it was not calibrated here."""
        if method not in self.methods:
            raise InputError(
                f"{self.out_dir}: no method {method!r} was calibrated there (it has "
                f"{', '.join(self.methods)})"
            )
        path = self.out_dir / weight_file_name(method)
        if not path.is_file():
            raise InputError(f"{method} weight file not found: {path}")
        return path


@dataclass(frozen=True)
class FleetResult:
    """A fleet run's output directory: one run's ``kpis.json``, or a sweep's ``sweep.csv``
    (one row per run, each run's files in a directory of its own); ``replay``: the speed
    tuning's report of a single run just made, ``wall_s`` its time and ``window_s`` its
    simulated span."""

    out_dir: Path
    kpis: dict | None = None
    sweep: pd.DataFrame | None = None
    replay: dict | None = None
    wall_s: float = 0.0
    window_s: tuple[float, float] = (0.0, 0.0)

    @classmethod
    def load(cls, out_dir: str | Path) -> FleetResult:
        out = Path(out_dir)
        if (out / "sweep.csv").is_file():
            return cls(out, sweep=pd.read_csv(out / "sweep.csv"))
        return cls(out, kpis=_json(out / "kpis.json", "a fleet run's directory"))
