"""Per-edge, per-period driving speeds tuned with SUMO in the loop.

SUMO drives an edge slower than its speed says: it adds the time at the edge's junction (micro's
signals, priorities, turns and acceleration; meso's headways) and, after a slow edge, time that
depends on that edge's speed. The recorded trips of a period are replayed (:func:`.replay.replay`),
and every passage of a vehicle over an inner edge of its route (SUMO's vehroute exit times) is
fitted by

    seconds on edge e  =  delay_e  +  drive_share * length_e / speed_e
                                   +  drag_m / speed of the edge before e

with one ``delay_e`` per edge (shrunk toward the median delay where an edge was passed only a
few times) and one ``drive_share`` and ``drag_m`` for the network. The speed that then drives
each edge in its calibrated time ``T_e`` is ``(drive_share * length_e + drag_m) / (T_e -
delay_e)``, within the bounds of :class:`TuningOptions`. Each later round refits the model to the
passages of every round (meso, whose rules the model describes), or adds to each edge's delay
what its passages still took beyond ``T_e`` (micro, where it describes them only roughly). The
rounds stop when the trips' mean error against their calibrated times stops falling, and the
best round's speeds are kept.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
import pandas as pd

from ..core.clock import format_clock
from ..core.errors import InputError
from ..core.network import Network
from ..core.weights import TravelTimes
from .replay import Traversals, replay, replay_table
from .simulation import SimulationConfig


@dataclass(frozen=True)
class TuningOptions:
    """``max_rounds``: SUMO runs per period at most (the first at the calibrated speeds);
    ``min_gain``: relative fall of the mean error below which the rounds stop;
    ``shrink_passages``: passages an edge's own delay weighs as much as the median delay;
    ``min_drive_share``: least share of ``T_e`` left to driving when the delay is subtracted;
    ``speed_cap``: highest speed as a multiple of the road's limit (micro; meso has no cap, its
    drag being an artefact of the model and not of the road); ``min_trips``: requests a period
    needs to be tuned on, ``max_trips``: the most it is tuned on (a sample);
    ``free_flow_period_s``: periods tuned on free-flow times, which have none."""

    max_rounds: int = 5
    min_gain: float = 0.02
    shrink_passages: float = 2.0
    min_drive_share: float = 0.25
    speed_cap: float = 1.5
    min_trips: int = 20
    max_trips: int = 2000
    free_flow_period_s: float = 1800.0

    def validated(self) -> TuningOptions:
        if self.max_rounds < 1:
            raise InputError(f"max_rounds must be at least 1, got {self.max_rounds}")
        if not (0 < self.min_drive_share <= 1 and self.speed_cap >= 1 and self.min_gain >= 0):
            raise InputError("need 0 < min_drive_share <= 1, speed_cap >= 1 and min_gain >= 0")
        if not (1 <= self.min_trips <= self.max_trips and self.free_flow_period_s > 0):
            raise InputError("need 1 <= min_trips <= max_trips and free_flow_period_s > 0")
        return self


@dataclass(frozen=True)
class EdgeDelays:
    """The fitted junction model: ``delay_s`` per edge, the network's ``drag_m`` and
    ``drive_share`` (how much of a change in length / speed the time on an edge follows)."""

    delay_s: np.ndarray
    drag_m: float
    drive_share: float = 1.0


def passage_terms(
    network: Network, passages: Traversals, speed_mps: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per passage of a round driven at ``speed_mps``: the edge, its seconds, its length /
    speed and the pace (s/m) of the edge before."""
    e = passages.edge
    return (
        e,
        passages.duration_s,
        network.length_m[e] / speed_mps[e],
        1.0 / speed_mps[passages.previous],
    )


def _shrunk_edge_means(
    n_edges: int, edge: np.ndarray, values: np.ndarray, shrink: float
) -> np.ndarray:
    """Each edge's mean of ``values`` over its passages, shrunk toward the median of those means
    by ``shrink`` passages; the median for an edge without passages."""
    count = np.bincount(edge, minlength=n_edges)
    sums = np.bincount(edge, values, minlength=n_edges)
    seen = count > 0
    median = float(np.median(sums[seen] / count[seen]))
    return np.where(seen, (sums + shrink * median) / (count + shrink), median)


def fit_delays(
    n_edges: int,
    edge: np.ndarray,
    duration_s: np.ndarray,
    drive_s: np.ndarray,
    pace_before: np.ndarray,
    shrink: float,
) -> EdgeDelays:
    """Least-squares fit of the junction model to passages (from :func:`passage_terms`).

    ``drive_share`` and ``drag_m`` come from the variation within each edge (a fixed-effects
    regression of the seconds on length / speed and on the pace of the edge before);
    ``drive_share`` is 1 until the passages of one edge were driven at different speeds, and
    stays within [0.5, 1.5], ``drag_m`` at least 0. Each edge's delay is the mean of what
    remains, shrunk toward the median over edges by ``shrink`` passages.
    """
    if len(edge) == 0:
        return EdgeDelays(np.zeros(n_edges), 0.0)
    count = np.bincount(edge, minlength=n_edges)

    def centred(x: np.ndarray) -> np.ndarray:
        return x - np.bincount(edge, x, minlength=n_edges)[edge] / count[edge]

    y, z1, z2 = centred(duration_s), centred(drive_s), centred(pace_before)
    # a regressor counts only where it varies within edges (not from rounding)
    vary1 = z1 @ z1 > 1e-6 * (drive_s @ drive_s)
    vary2 = z2 @ z2 > 1e-6 * (pace_before @ pace_before)
    share, drag = 1.0, 0.0
    if vary1 and vary2:
        gram = np.array([[z1 @ z1, z1 @ z2], [z1 @ z2, z2 @ z2]])
        share, drag = np.linalg.lstsq(gram, np.array([z1 @ y, z2 @ y]), rcond=None)[0]
    elif vary1:
        share = float(z1 @ y) / float(z1 @ z1)
    elif vary2:
        drag = float(z2 @ (y - z1)) / float(z2 @ z2)
    share, drag = float(np.clip(share, 0.5, 1.5)), max(float(drag), 0.0)
    rest = duration_s - share * drive_s - drag * pace_before
    return EdgeDelays(_shrunk_edge_means(n_edges, edge, rest, shrink), drag, share)


def edge_residuals_s(
    n_edges: int, passages: Traversals, target_s: np.ndarray, shrink: float
) -> np.ndarray:
    """Each edge's mean seconds beyond its target over ``passages``, shrunk toward the median
    over edges by ``shrink`` passages (the median where none passed)."""
    if len(passages.edge) == 0:
        return np.zeros(n_edges)
    e = passages.edge
    return _shrunk_edge_means(n_edges, e, passages.duration_s - target_s[e], shrink)


def tuned_drive_s(
    network: Network,
    target_s: np.ndarray,
    delays: EdgeDelays,
    meso: bool,
    options: TuningOptions,
) -> np.ndarray:
    """Seconds to drive each edge at (length / speed) so that SUMO takes ``target_s`` on it."""
    room = np.maximum(target_s - delays.delay_s, options.min_drive_share * target_s)
    speed = (delays.drive_share * network.length_m + delays.drag_m) / room
    if not meso:
        cap = np.maximum(network.speed_mps * options.speed_cap, network.length_m / target_s)
        speed = np.minimum(speed, cap)
    return network.length_m / speed


@dataclass
class PeriodTuning:
    """The tuning of one period: the kept drive times and the delays they came from, every
    round's replay table, and the trips of the first round and of the kept one."""

    begin_s: float
    end_s: float
    drive_s: np.ndarray
    delays: EdgeDelays
    rounds: list[dict] = field(default_factory=list)
    kept_round: int = 0
    first: pd.DataFrame | None = None
    kept: pd.DataFrame | None = None

    def report(self) -> dict:
        return {
            "begin_s": self.begin_s,
            "end_s": self.end_s,
            "kept_round": self.kept_round,
            "rounds": self.rounds,
        }


def _mean_error_s(trips: pd.DataFrame) -> float:
    ok = trips.dropna(subset=["simulated_s", "calibrated_s"])
    return float(np.mean(np.abs(ok.simulated_s - ok.calibrated_s))) if len(ok) else math.inf


def tune_period(
    network: Network,
    requests: pd.DataFrame,
    traveltimes: TravelTimes,
    config: SimulationConfig,
    options: TuningOptions = TuningOptions(),
) -> PeriodTuning:
    """Drive times for the edges in ``[config.begin_s, config.end_s)`` (one period of
    ``traveltimes``), tuned on the requests of that window in SUMO's mode of ``config``."""
    options = options.validated()
    meso = config.meso
    target = traveltimes.at(config.begin_s, network)
    delays = EdgeDelays(np.zeros(network.n_edges), 0.0)
    drive, routes = target.copy(), None
    terms: list[tuple[np.ndarray, ...]] = []
    result = PeriodTuning(config.begin_s, config.end_s, drive, delays)
    best = math.inf
    for k in range(options.max_rounds):
        trips = replay(network, requests, traveltimes, config, drive, routes)
        routes = trips.attrs["routes"]
        error = _mean_error_s(trips)
        table = replay_table(trips)
        table["mean_abs_error_s"] = round(error, 3)
        result.rounds.append(table)
        if k == 0:
            result.first = trips
        if not error < best:
            break
        gain = (best - error) / best if math.isfinite(best) else 1.0
        best, result.kept_round, result.kept = error, k, trips
        result.drive_s, result.delays = drive, delays
        if gain < options.min_gain or k + 1 == options.max_rounds:
            break
        passages: Traversals = trips.attrs["traversals"]
        if k == 0 or meso:
            terms.append(passage_terms(network, passages, network.length_m / drive))
            pooled = (np.concatenate(x) for x in zip(*terms))
            delays = fit_delays(network.n_edges, *pooled, options.shrink_passages)
        else:
            rest = edge_residuals_s(network.n_edges, passages, target, options.shrink_passages)
            delays = replace(delays, delay_s=delays.delay_s + rest)
        table["drag_m"] = round(delays.drag_m, 3)
        table["drive_share"] = round(delays.drive_share, 3)
        table["median_delay_s"] = round(float(np.median(delays.delay_s)), 3)
        drive = tuned_drive_s(network, target, delays, meso, options)
    return result


@dataclass
class SpeedTuning:
    """Tuned drive times for the periods of a window (``driving``: drive seconds per edge and
    period, on the periods of the calibrated ``traveltimes``), with each tuned period's rounds."""

    meso: bool
    driving: TravelTimes
    periods: list[PeriodTuning]

    def report(self) -> dict:
        """``rounds``: the replay tables of every tuned period's trips pooled, first at the
        calibrated speeds, then at the tuned ones; ``periods``: each period's own rounds."""
        first = pd.concat([p.first for p in self.periods], ignore_index=True)
        kept = pd.concat([p.kept for p in self.periods], ignore_index=True)
        return {
            "network": self.driving.name,
            "mode": "meso" if self.meso else "micro",
            "window_s": [float(self.driving.begin_s[0]), float(self.driving.end_s[-1])],
            "rounds": [replay_table(first), replay_table(kept)],
            "sumo_runs": sum(len(p.rounds) for p in self.periods),
            "periods": [p.report() for p in self.periods],
        }


def tuning_periods(
    traveltimes: TravelTimes, network: Network, begin_s: float, end_s: float, period_s: float
) -> TravelTimes:
    """The periods of ``traveltimes`` that overlap ``[begin_s, end_s)``; if none does (free
    flow), periods of ``period_s`` from midnight at free-flow times."""
    hit = (traveltimes.begin_s < end_s) & (traveltimes.end_s > begin_s)
    if hit.any():
        return TravelTimes(
            traveltimes.name,
            traveltimes.begin_s[hit],
            traveltimes.end_s[hit],
            traveltimes.traveltime_s[hit],
        )
    begins = np.arange(np.floor(begin_s / period_s) * period_s, end_s, period_s)
    times = np.repeat(network.free_flow_time_s[None, :], len(begins), axis=0)
    return TravelTimes(traveltimes.name, begins, begins + period_s, times)


def tune_window(
    network: Network,
    requests: pd.DataFrame,
    traveltimes: TravelTimes,
    config: SimulationConfig,
    options: TuningOptions = TuningOptions(),
) -> SpeedTuning:
    """Tune every period of ``traveltimes`` in ``[config.begin_s, config.end_s)`` that has at
    least ``options.min_trips`` requests (at most ``options.max_trips`` of them, drawn with
    ``config.seed``), in SUMO's mode of ``config``; other periods take the delays of the
    nearest tuned one."""
    options = options.validated()
    begin_s, end_s, meso = config.begin_s, config.end_s, config.meso
    periods = tuning_periods(traveltimes, network, begin_s, end_s, options.free_flow_period_s)
    t = requests.request_time_s.to_numpy()
    tuned: dict[int, PeriodTuning] = {}
    rng = np.random.default_rng(config.seed)
    for i, (b, e) in enumerate(zip(periods.begin_s, periods.end_s)):
        inside = np.flatnonzero((t >= b) & (t < e) & (requests.origin != requests.destination))
        if len(inside) < options.min_trips:
            continue
        if len(inside) > options.max_trips:
            inside = np.sort(rng.choice(inside, options.max_trips, replace=False))
        window = replace(config, begin_s=float(b), end_s=float(e))
        tuned[i] = tune_period(network, requests.iloc[inside], periods, window, options)
    if not tuned:
        raise InputError(
            f"no period between {format_clock(begin_s)} and {format_clock(end_s)} has "
            f"{options.min_trips} recorded trips to tune the driving speeds on"
        )
    drive = np.empty_like(periods.traveltime_s)
    for i in range(len(periods.begin_s)):
        if i in tuned:
            drive[i] = tuned[i].drive_s
        else:
            near = min(tuned, key=lambda j: (abs(j - i), j))
            drive[i] = tuned_drive_s(
                network, periods.traveltime_s[i], tuned[near].delays, meso, options
            )
    driving = TravelTimes(periods.name, periods.begin_s, periods.end_s, drive)
    return SpeedTuning(meso, driving, [tuned[i] for i in sorted(tuned)])
