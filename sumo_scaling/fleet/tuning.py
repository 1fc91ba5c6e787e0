"""Per-edge, per-period driving speeds tuned with SUMO in the loop.

SUMO drives an edge slower than its speed says: it adds the time at the edge's junction (micro's
signals, priorities, turns and acceleration; meso's headways) and, after a slow edge, time that
depends on that edge's speed. The recorded trips of a period are replayed (:func:`.replay.replay`)
on their shortest-distance routes and on their fastest routes by the calibrated times, and every
passage of a vehicle over an inner edge of its route (SUMO's vehroute exit times) is fitted by

    seconds on edge e  =  delay_e  +  drive_share * length_e / speed_e
                                   +  drag_m / speed of the edge before e

with one ``delay_e`` per edge (shrunk toward the median delay where an edge was passed only a
few times) and one ``drive_share`` and ``drag_m`` for the network. The speed that then drives
each edge in its calibrated time ``T_e`` is ``(drive_share * length_e + drag_m) / (T_e -
delay_e)``, within the bounds of :class:`TuningOptions`. Where no speed within them is fast
enough (an edge calibrated near free flow whose delay at a signal alone nearly fills ``T_e``),
the replayed routes through that edge take the shortfall from their other edges: the edge times
asked of SUMO are the bounded least-squares fit of the routes' calibrated times, each edge held
close to its own (:func:`route_balanced_s`). Each later round refits the model to the passages of
every round (meso, whose rules the model describes), or adds to each edge's delay what its
passages still took beyond the time asked (micro, where it describes them only roughly). The
rounds stop when the trips' mean error against their calibrated times stops falling, and the
best round's speeds are kept.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
import pandas as pd
import scipy.sparse as sp

from ..core.clock import format_clock
from ..core.errors import InputError
from ..core.network import Network
from ..core.weights import TravelTimes
from .config import SimulationConfig
from .replay import Traversals, replay, replay_table


@dataclass(frozen=True)
class TuningOptions:
    """``max_rounds``: SUMO runs per period at most (the first at the calibrated speeds);
    ``min_gain``: relative fall of the mean error below which the rounds stop;
    ``shrink_passages``: passages an edge's own delay weighs as much as the median delay;
    ``min_drive_share``: least share of ``T_e`` left to driving when the delay is subtracted;
    ``speed_cap``: highest speed as a multiple of the road's limit (micro; meso has no cap, its
    drag being an artefact of the model and not of the road); ``min_trips``: requests a period
    needs to be tuned on, ``max_trips``: the most it is tuned on (a sample);
    ``free_flow_period_s``: periods tuned on free-flow times, which have none;
    ``edge_weight``: how much each edge's own calibrated time weighs, per route driving it,
    against the routes' times where an edge cannot be driven in its own
    (:func:`route_balanced_s`); ``fastest_routes``: every trip is replayed on its fastest route
    by the calibrated times as well, the route a taxi or duarouter takes on them."""

    max_rounds: int = 5
    min_gain: float = 0.02
    shrink_passages: float = 2.0
    min_drive_share: float = 0.25
    speed_cap: float = 1.5
    min_trips: int = 20
    max_trips: int = 2000
    free_flow_period_s: float = 1800.0
    edge_weight: float = 0.1
    fastest_routes: bool = True

    def validated(self) -> TuningOptions:
        if self.max_rounds < 1:
            raise InputError(f"max_rounds must be at least 1, got {self.max_rounds}")
        if not (0 < self.min_drive_share <= 1 and self.speed_cap >= 1 and self.min_gain >= 0):
            raise InputError("need 0 < min_drive_share <= 1, speed_cap >= 1 and min_gain >= 0")
        if not self.edge_weight > 0:
            raise InputError(f"edge_weight must be positive, got {self.edge_weight}")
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
    n_edges: int, passages: Traversals, asked_s: np.ndarray, shrink: float
) -> np.ndarray:
    """Each edge's mean seconds beyond ``asked_s`` over ``passages``, shrunk toward the median
    over edges by ``shrink`` passages (the median where none passed)."""
    if len(passages.edge) == 0:
        return np.zeros(n_edges)
    e = passages.edge
    return _shrunk_edge_means(n_edges, e, passages.duration_s - asked_s[e], shrink)


def _speed_cap_mps(network: Network, target_s: np.ndarray, options: TuningOptions) -> np.ndarray:
    return np.maximum(network.speed_mps * options.speed_cap, network.length_m / target_s)


def shortest_edge_s(
    network: Network,
    target_s: np.ndarray,
    delays: EdgeDelays,
    meso: bool,
    options: TuningOptions,
) -> np.ndarray:
    """The fewest seconds the junction model lets SUMO take on each edge: its delay plus the
    least driving time the bounds of :class:`TuningOptions` allow."""
    room = options.min_drive_share * target_s
    if not meso:
        reach = delays.drive_share * network.length_m + delays.drag_m
        room = np.maximum(room, reach / _speed_cap_mps(network, target_s, options))
    return delays.delay_s + room


def trip_end_s(
    trips: pd.DataFrame, routes: sp.csr_matrix, asked_s: np.ndarray, passages: Traversals
) -> float:
    """Mean seconds a replayed trip took beyond its edges: its simulated time less the shares
    of ``asked_s`` its route drives and less what its inner edges' passages took beyond
    ``asked_s`` (starting, stopping, the whole junction after a partly driven first edge)."""
    arrived = trips.simulated_s.notna().to_numpy()
    if not arrived.any():
        return 0.0
    asked_routes = float((routes @ asked_s)[arrived].sum())
    beyond = float(np.sum(passages.duration_s - asked_s[passages.edge]))
    return (float(trips.simulated_s[arrived].sum()) - asked_routes - beyond) / int(arrived.sum())


def route_balanced_s(
    routes: sp.csr_matrix,
    target_s: np.ndarray,
    shortest_s: np.ndarray,
    edge_weight: float,
    end_s: float = 0.0,
) -> np.ndarray:
    """Edge seconds y >= ``shortest_s`` that keep ``routes`` (routes x edges, the share of each
    edge driven) at their times on ``target_s``, with ``end_s`` seconds that each route takes
    beyond its edges (:func:`trip_end_s`).

    min ||R y + end_s - R T||² + ``edge_weight`` Σ_e r_e (y_e - T_e)² (r_e: the routes' shares
    of edge e): where an edge cannot be driven in its target, the routes through it take the
    difference from their other edges. y = T where every edge can and ``end_s`` is 0; edges no
    route drives keep max(T, ``shortest_s``).
    """
    from scipy.optimize import minimize

    y = np.maximum(target_s, shortest_s)
    share = np.asarray(routes.sum(axis=0)).ravel()
    used = np.flatnonzero(share > 0)
    if end_s == 0 and not np.any(shortest_s[used] > target_s[used]):
        return y
    r = routes[:, used].tocsr()
    rt = r.T.tocsr()
    t, lo, w = target_s[used], shortest_s[used], edge_weight * share[used]
    route_s = r @ t - end_s * (np.diff(r.indptr) > 0)
    scale = np.sqrt(2.0 * np.asarray(r.multiply(r).sum(axis=0)).ravel() + 2.0 * w)

    def value_grad(u: np.ndarray) -> tuple[float, np.ndarray]:
        x = u / scale
        res, dev = r @ x - route_s, x - t
        return float(res @ res + w @ (dev * dev)), (2.0 * (rt @ res) + 2.0 * w * dev) / scale

    found = minimize(
        value_grad,
        y[used] * scale,
        jac=True,
        method="L-BFGS-B",
        bounds=[(b, None) for b in lo * scale],
        options={"maxiter": 5000, "ftol": 1e-12, "gtol": 1e-9},
    )
    y[used] = np.maximum(found.x / scale, lo)
    return y


def drive_for_s(
    network: Network,
    edge_s: np.ndarray,
    target_s: np.ndarray,
    delays: EdgeDelays,
    meso: bool,
    options: TuningOptions,
) -> np.ndarray:
    """Seconds to drive each edge at (length / speed) so that SUMO takes ``edge_s`` on it, by
    the junction model and within the bounds of :class:`TuningOptions` (``target_s``: the
    calibrated times the least driving share is a share of)."""
    room = np.maximum(edge_s - delays.delay_s, options.min_drive_share * target_s)
    speed = (delays.drive_share * network.length_m + delays.drag_m) / room
    if not meso:
        speed = np.minimum(speed, _speed_cap_mps(network, target_s, options))
    return network.length_m / speed


def expected_edge_s(network: Network, drive_s: np.ndarray, delays: EdgeDelays) -> np.ndarray:
    """The seconds the junction model expects SUMO to take on each edge driven at
    length / ``drive_s``."""
    reach = delays.drive_share * network.length_m + delays.drag_m
    return delays.delay_s + reach * drive_s / network.length_m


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
        trips = replay(
            network, requests, traveltimes, config, drive, routes, options.fastest_routes
        )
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
        along = trips.attrs["route_matrix"]
        asked = expected_edge_s(network, drive, delays)
        end_s = trip_end_s(trips, along, asked, passages)
        if k == 0 or meso:
            terms.append(passage_terms(network, passages, network.length_m / drive))
            pooled = (np.concatenate(x) for x in zip(*terms))
            delays = fit_delays(network.n_edges, *pooled, options.shrink_passages)
        else:
            rest = edge_residuals_s(network.n_edges, passages, asked, options.shrink_passages)
            delays = replace(delays, delay_s=delays.delay_s + rest)
        shortest = shortest_edge_s(network, target, delays, meso, options)
        driven = np.asarray(along.sum(axis=0)).ravel() > 0
        table["drag_m"] = round(delays.drag_m, 3)
        table["drive_share"] = round(delays.drive_share, 3)
        table["median_delay_s"] = round(float(np.median(delays.delay_s)), 3)
        table["trip_end_s"] = round(end_s, 3)
        table["edges_over_target"] = int(np.sum(driven & (shortest > target)))
        edge_s = route_balanced_s(along, target, shortest, options.edge_weight, end_s)
        drive = drive_for_s(network, edge_s, target, delays, meso, options)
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
            target = periods.traveltime_s[i]
            drive[i] = drive_for_s(network, target, target, tuned[near].delays, meso, options)
    driving = TravelTimes(periods.name, periods.begin_s, periods.end_s, drive)
    return SpeedTuning(meso, driving, [tuned[i] for i in sorted(tuned)])
