"""AMoD fleet simulation in libsumo: SUMO taxis driven by the batch operator of ``controller``.

Requests become SUMO persons with a taxi ride at their request time; taxis use the ``traci``
dispatch algorithm, so only :class:`~sumo_scaling.controller.FleetController` assigns them. At
every period of the travel times, each edge's time is set for routing
(``edge.adaptTraveltime``, and in the rerouting engine that taxis route with) and its speed so that
vehicles also drive at it (``edge.setMaxSpeed``).
A rebalancing move is a ride of a placeholder person at the target (the only way to move an idle
taxi that works in both micro and meso); its distance is counted as repositioning.
"""

from __future__ import annotations

import heapq
import json
import os
import time
import xml.etree.ElementTree as ET
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
import scipy.sparse as sp

from .controller import FleetController, OperatorParams
from .errors import InputError, write_text_atomic
from .network import Network, sumo_binary
from .periods import DAY_S
from .trips import load_zones
from .weights import traveltime_matrix, write_table

PHANTOM = "rebalance:"


@dataclass(frozen=True)
class SimulationConfig:
    """Parameters of one fleet simulation (times in seconds from midnight of the simulated day)."""

    fleet: int = 100
    begin_s: float = 0.0
    end_s: float = float(DAY_S)
    seed: int = 0
    meso: bool = False
    operator: OperatorParams = OperatorParams()
    cell_m: float = 1000.0
    zones: str = ""  # GeoJSON of rebalancing zones; "" = grid cells of cell_m
    pickup_duration_s: float = 0.0
    dropoff_duration_s: float = 0.0
    speed_correction: float = 1.0
    max_open_per_vehicle: int = 2

    def validated(self) -> SimulationConfig:
        if int(self.fleet) != self.fleet or self.fleet < 1:
            raise InputError(f"fleet must be a positive whole number, got {self.fleet}")
        if not self.end_s > self.begin_s >= 0:
            raise InputError(f"need 0 <= begin < end, got {self.begin_s} and {self.end_s}")
        op = self.operator
        if not (op.batch_s >= 1 and op.max_wait_s > 0 and op.rebalance_s > 0):
            raise InputError("batch_s must be at least 1 s, max_wait_s and rebalance_s positive")
        if not (self.speed_correction > 0 and self.cell_m > 0):
            raise InputError("speed_correction and cell_m must be positive")
        if self.max_open_per_vehicle < 1:
            raise InputError("max_open_per_vehicle must be at least 1")
        if self.zones:
            load_zones(self.zones)  # a clear error now rather than once SUMO runs
        return self


def parse_clock(text: str | float, what: str = "time") -> float:
    """``HH:MM`` (or seconds) to seconds from midnight; ``24:00`` is the end of the day."""
    if isinstance(text, (int, float)):
        return float(text)
    hh, sep, mm = str(text).partition(":")
    try:
        h, m = int(hh), int(mm)
    except ValueError:
        h = m = -1
    if not sep or not (0 <= h <= 48 and 0 <= m < 60):
        raise InputError(f"{what} must be HH:MM, got {text!r}")
    return float(h * 3600 + m * 60)


@dataclass(frozen=True)
class TravelTimes:
    """Edge travel times per interval (``traveltime_s``: intervals x edges); none = free flow."""

    name: str
    begin_s: np.ndarray
    end_s: np.ndarray
    traveltime_s: np.ndarray

    @classmethod
    def free_flow(cls, network: Network) -> TravelTimes:
        return cls("free", np.zeros(0), np.zeros(0), np.zeros((0, network.n_edges)))

    @classmethod
    def from_weight_file(cls, path: str | Path, network: Network, name: str | None = None):
        begins, ends, tt = traveltime_matrix(path, network)
        return cls(name or Path(path).stem.removeprefix("weights_"), begins, ends, tt)

    def interval(self, t: float) -> int:
        """Index of the interval containing ``t`` (-1: none, free flow)."""
        hit = np.flatnonzero((self.begin_s <= t) & (t < self.end_s))
        return int(hit[0]) if len(hit) else -1

    def at(self, t: float, network: Network) -> np.ndarray:
        i = self.interval(t)
        return network.free_flow_time_s if i < 0 else self.traveltime_s[i]

    def changes(self, begin: float, end: float) -> list[float]:
        """Times in ``(begin, end)`` where the interval changes."""
        edges = np.concatenate([self.begin_s, self.end_s])
        return sorted({float(t) for t in edges if begin < t < end})

    def least(self, begin: float, end: float, network: Network) -> np.ndarray:
        """Every edge's least travel time in ``[begin, end)``."""
        return np.min([self.at(t, network) for t in [begin, *self.changes(begin, end)]], axis=0)


@dataclass
class SimulationResult:
    kpis: dict
    requests: pd.DataFrame
    vehicles: pd.DataFrame
    wall_s: float
    tripinfo: Path | None = None
    written: dict[str, Path] = field(default_factory=dict)


def _vtype_file(path: Path, config: SimulationConfig) -> Path:
    path.write_text(
        "<additional>\n"
        '    <vType id="taxi" vClass="passenger" personCapacity="1" speedDev="0">\n'
        '        <param key="has.taxi.device" value="true"/>\n'
        '        <param key="has.rerouting.device" value="true"/>\n'
        f'        <param key="device.taxi.pickUpDuration" value="{config.pickup_duration_s}"/>\n'
        f'        <param key="device.taxi.dropOffDuration" value="{config.dropoff_duration_s}"/>\n'
        "    </vType>\n"
        '    <vType id="replay" vClass="passenger" speedDev="0"/>\n'
        "</additional>\n"
    )
    return path


def start_sumo(
    network: Network,
    work: Path,
    config: SimulationConfig,
    tripinfo: Path,
    landmarks: Path | None = None,
) -> None:
    """Start libsumo headless with the taxi device under TraCI dispatch.

    With ``landmarks`` (from :func:`write_landmarks`), taxis route with SUMO's landmark A*
    (ALT), which SUMO loads when it inserts the first taxi.
    """
    import libsumo

    args = [
        sumo_binary("sumo"),
        "-n",
        str(network.path),
        "-a",
        str(_vtype_file(work / "types.add.xml", config)),
        "--begin",
        f"{config.begin_s:.0f}",
        "--seed",
        str(config.seed),
        "--device.taxi.dispatch-algorithm",
        "traci",
        "--device.taxi.dispatch-period",
        "1",
        "--device.taxi.idle-algorithm",
        "stop",
        # taxis route on the edges' speeds (set per period), not on SUMO's measured mean speeds:
        # no rerouting-device adaptation, which also cost a tenth of the run
        "--routing-algorithm",
        "astar",
        "--device.rerouting.adaptation-interval",
        "0",
        "--tripinfo-output",
        str(tripinfo),
        "--tripinfo-output.write-unfinished",
        "--statistic-output",
        str(work / "statistics.xml"),
        "--error-log",
        str(work / "sumo-messages.log"),
        "--no-step-log",
        "--no-warnings",
        "--duration-log.disable",
    ]
    if config.meso:
        args.append("--mesosim")
    if landmarks is not None:
        args += ["--astar.landmark-distances", str(landmarks)]
    libsumo.start(args)


def write_landmarks(
    network: Network, path: Path, least_s: np.ndarray, candidates: np.ndarray, n: int = 16
) -> Path | None:
    """SUMO's landmark table for A* (ALT), on the least travel times of the run.

    Landmarks are the ``candidates`` (a mask over edges, mutually reachable: the operator's
    served edges) farthest from the centre in ``n`` angular sectors; their distances
    from and to every edge are shortest paths on ``least_s`` and the junctions' fixed times, so
    the bounds hold in every period. ``None`` (plain A*) for a network that SUMO numbers
    differently from :class:`Network` (crossings, walking areas).
    """
    from scipy.sparse.csgraph import dijkstra

    if network.n_other_edges:
        return None
    n_e = network.n_edges
    graph = sp.csr_matrix(
        (least_s[network.arc_to] + network.arc_via_time_s, (network.arc_from, network.arc_to)),
        shape=(n_e, n_e),
    )
    xy = network.centroid_xy
    cand = np.flatnonzero(candidates & np.isfinite(xy).all(axis=1))
    d = xy[cand] - xy[cand].mean(axis=0)
    sector = ((np.arctan2(d[:, 1], d[:, 0]) + np.pi) / (2 * np.pi) * n).astype(int) % n
    order = np.lexsort((-np.hypot(d[:, 0], d[:, 1]), sector))
    marks = cand[order[np.r_[True, sector[order][1:] != sector[order][:-1]]]]
    # SUMO's distances leave out the costs of both end edges
    dist_from = dijkstra(graph, indices=marks) - least_s[None, :]
    dist_to = dijkstra(graph.T.tocsr(), indices=marks) - least_s[marks][:, None]
    lines = [f"{network.edge_id[m]}\n" for m in marks]
    for i, m in enumerate(marks):
        lm = network.edge_id[m]
        pair = [np.floor(np.clip(x[i], 0, None) * 1000) / 1000 for x in (dist_from, dist_to)]
        for e, df, dt in zip(network.edge_id, *(np.where(np.isfinite(x), x, -1) for x in pair)):
            lines.append(f"{lm} {e} {df:.3f} {dt:.3f}\n")
    return write_text_atomic(path, "".join(lines))


def apply_traveltimes(
    network: Network,
    traveltime_s: np.ndarray,
    speed_correction: float,
    router_vehicle: str | None = None,
) -> None:
    """Routing times and driving speeds of every edge for the current period.

    Taxis route with SUMO's rerouting engine, which keeps its own edge times: with
    ``router_vehicle`` (any vehicle with a rerouting device) they are set too.
    """
    import libsumo

    speed = network.length_m / traveltime_s * speed_correction
    for e, tt, v in zip(network.edge_id, traveltime_s.tolist(), speed.tolist()):
        libsumo.edge.adaptTraveltime(e, tt)
        libsumo.edge.setMaxSpeed(e, v)
        if router_vehicle is not None:
            libsumo.vehicle.setParameter(router_vehicle, f"device.rerouting.edge:{e}", str(tt))


class _Fleet:
    """The operator's view of its vehicles: open reservations and when and where each is free."""

    def __init__(self, ids: list[str], edge: np.ndarray, pos: np.ndarray, now: float):
        self.ids = ids
        self.row = {v: i for i, v in enumerate(ids)}
        self.queue: list[list[str]] = [[] for _ in ids]
        # a request assigned to a busy taxi, sent to SUMO once the taxi is idle: dispatching a
        # taxi that has customers duplicates its driven route in SUMO, which makes every later
        # dispatch of that taxi slower (a 24 h run slowed from 100x to 4x real time by 08:00)
        self.deferred: dict[int, str] = {}
        self.free_s = np.full(len(ids), float(now))
        self.free_edge = edge.copy()
        self.free_pos = pos.copy()
        self.gone = np.zeros(len(ids), bool)  # left the network


class _Run:
    """One simulation: state shared by the batch, deadline and rebalancing steps."""

    def __init__(self, network, requests, route_matrix, config, traveltimes):
        self.net = network
        self.req = requests
        self.route = route_matrix
        self.cfg = config
        self.tt = traveltimes
        zones = load_zones(config.zones) if config.zones else None
        self.ctl = FleetController(network, config.operator, config.cell_m, zones=zones)
        n = len(requests)
        self.status = np.array(["pending"] * n, dtype=object)
        self.vehicle = np.array([""] * n, dtype=object)
        self.row_of = {r: i for i, r in enumerate(requests.request_id)}
        self.counts: Counter = Counter()
        self.errors: list[str] = []
        self.res_id: dict[str, str] = {}
        self.dest: dict[str, tuple[int, float]] = {}
        self.deadlines: list[tuple[float, str]] = []
        self.phantom_pending: list[tuple[str, int]] = []
        self.phantom_active: dict[str, tuple[int, float]] = {}
        self.reposition_m = np.zeros(config.fleet)
        self.n_phantom = 0
        self.next_request = 0

    # --- setup -------------------------------------------------------------------------------
    def insert_fleet(self) -> _Fleet:
        import libsumo

        rng = np.random.default_rng(self.cfg.seed)
        meso = self.cfg.meso
        ok = self.ctl.wait_edge & (self.ctl.wait_next >= 0) if meso else self.ctl.wait_edge
        served = np.flatnonzero(ok)
        if len(served) == 0:
            raise InputError(f"{self.net.path}: no connected edge long enough for taxis")
        w = self.net.length_m[served]
        edge = rng.choice(served, size=self.cfg.fleet, p=w / w.sum())
        pos = self.net.length_m[edge] * rng.uniform(0.1, 0.9, self.cfg.fleet)
        # meso places a vehicle at the start of its first segment; a taxi whose first stop is on
        # that edge in a run beginning at time 0 never leaves it: it waits on the next edge
        wait = self.ctl.wait_next[edge] if meso else edge
        if meso:
            pos[:] = 0.0
        ids = [f"taxi{i}" for i in range(self.cfg.fleet)]
        for vid, e, p, we in zip(ids, edge, pos, wait):
            eid, wid = self.net.edge_id[e], self.net.edge_id[we]
            libsumo.route.add(f"route:{vid}", [eid] if we == e else [eid, wid])
            libsumo.vehicle.add(
                vid, f"route:{vid}", typeID="taxi", depart="now", departPos=f"{p:.2f}", line="taxi"
            )
            # a parking stop the idle taxi waits at (without one, it leaves at its edge's end),
            # on the first lane it may stop on (lane 0 can be a bus lane)
            for lane in range(libsumo.edge.getLaneNumber(wid)):
                try:
                    libsumo.vehicle.setStop(
                        vid, wid, pos=float(self.net.length_m[we]), laneIndex=lane, flags=1
                    )
                    break
                except libsumo.TraCIException:
                    continue
            else:
                self._error(f"{vid}: no lane of {wid} to wait on")
        return _Fleet(
            ids, wait, np.where(wait == edge, pos, self.net.length_m[wait]), self.cfg.begin_s
        )

    def add_persons(self, until_s: float) -> list[int]:
        """Persons for the requests up to ``until_s``; requests the operator cannot route (and in
        meso, rides within one edge) are marked unroutable and never enter SUMO."""

        req, added = self.req, []
        t = req.request_time_s.to_numpy()
        served = self.ctl.served_edge
        while self.next_request < len(req) and t[self.next_request] < until_s:
            i = self.next_request
            self.next_request += 1
            o, d = int(req.origin.iat[i]), int(req.destination.iat[i])
            # meso cannot drop off a ride that stays within one segment (see _add_phantom)
            if not (served[o] and served[d]) or (self.cfg.meso and o == d):
                self.status[i] = "unroutable"
                continue
            pid = req.request_id.iat[i]
            arrival = float(req.destination_pos_m.iat[i])
            if not self._add_rider(pid, o, float(req.origin_pos_m.iat[i]), t[i], d, arrival):
                self.status[i] = "unroutable"
                continue
            self.dest[pid] = (d, arrival)
            added.append(i)
        return added

    def _add_rider(self, pid: str, edge: int, pos: float, depart: float, to: int, arrival: float):
        """A SUMO person waiting from ``depart`` for a taxi ride; False if SUMO refuses it."""
        import libsumo

        try:
            libsumo.person.add(pid, self.net.edge_id[edge], float(pos), float(depart))
            stage = libsumo.TraCIStage(
                libsumo.STAGE_DRIVING,
                line="taxi",
                edges=[self.net.edge_id[to]],
                arrivalPos=float(arrival),
                destStop="",
            )
            libsumo.person.appendStage(pid, stage)
        except libsumo.TraCIException as exc:
            self._error(f"person {pid}: {exc}")
            return False
        return True

    def _error(self, msg: str) -> None:
        self.counts["libsumo_errors"] += 1
        if len(self.errors) < 20:
            self.errors.append(msg)

    # --- one batch ---------------------------------------------------------------------------
    def refresh(self, fleet: _Fleet, now: float) -> dict[str, int]:
        """Sync open reservations and idle vehicles with SUMO; returns state per open person."""
        import libsumo

        state = self._states()
        alive = set(libsumo.vehicle.getTaxiFleet(-1))
        fleet.gone |= np.array([v not in alive for v in fleet.ids])
        for i, q in enumerate(fleet.queue):
            if q:
                fleet.queue[i] = [p for p in q if p in state]
        for vid in libsumo.vehicle.getTaxiFleet(0):
            i = fleet.row[vid]
            if i in fleet.deferred:
                fleet.queue[i] = [fleet.deferred[i]]
                continue
            fleet.queue[i] = []
            fleet.free_s[i] = now
            edge = libsumo.vehicle.getRoadID(vid)
            if edge.startswith(":") or edge == "":
                continue
            fleet.free_edge[i] = self.net.index([edge])[0]
            fleet.free_pos[i] = min(
                libsumo.vehicle.getLanePosition(vid), self.net.length_m[fleet.free_edge[i]]
            )
        return state

    def batch(self, fleet: _Fleet, now: float, new: list[int]) -> None:

        state = self.refresh(fleet, now)
        waiting = [i for i in new if state.get(self.req.request_id.iat[i], 0) in (1, 2)]
        for i in new:
            if self.status[i] == "pending" and i not in waiting:
                self.status[i] = "lost_in_sumo"
        open_n = np.array([len(q) for q in fleet.queue])
        avail = np.flatnonzero((open_n < self.cfg.max_open_per_vehicle) & ~fleet.gone)
        assigned: set[int] = set()
        if waiting and len(avail):
            rows = np.array(waiting)
            req = self.req
            budget = req.request_time_s.to_numpy()[rows] + self.cfg.operator.max_wait_s - now
            result = self.ctl.assign(
                req.origin.to_numpy()[rows],
                req.origin_pos_m.to_numpy()[rows],
                req.distance_m.to_numpy()[rows],
                budget,
                fleet.free_edge[avail],
                fleet.free_pos[avail],
                np.maximum(fleet.free_s[avail] - now, 0.0),
                open_n[avail] > 0,
            )
            self.counts["candidate_pairs"] += result.n_candidates
            od_s = self.route[rows[result.request]] @ self.ctl.traveltime_s
            for k, (ri, vi) in enumerate(zip(result.request, result.vehicle)):
                i, v = int(rows[ri]), int(avail[vi])
                pid = req.request_id.iat[i]
                busy = bool(fleet.queue[v])
                if busy or self._dispatch(fleet, v, pid):
                    fleet.queue[v].append(pid)
                    if busy:
                        fleet.deferred[v] = pid
                    assigned.add(i)
                    self.status[i] = "assigned"
                    self.vehicle[i] = fleet.ids[v]
                    start = max(now, fleet.free_s[v])
                    fleet.free_s[v] = start + result.pickup_s[k] + od_s[k]
                    fleet.free_s[v] += self.cfg.pickup_duration_s + self.cfg.dropoff_duration_s
                    fleet.free_edge[v], fleet.free_pos[v] = self.dest[pid]
                    deadline = req.request_time_s.iat[i] + self.cfg.operator.max_wait_s
                    heapq.heappush(self.deadlines, (deadline, pid))
        for i in waiting:
            if i not in assigned:
                self.status[i] = "rejected"
                self._remove(self.req.request_id.iat[i])

    def _dispatch(self, fleet: _Fleet, v: int, pid: str) -> bool:
        """Send idle taxi ``v`` to request ``pid``."""
        import libsumo

        try:
            libsumo.vehicle.dispatchTaxi(fleet.ids[v], [self.res_id[pid]] * 2)
        except libsumo.TraCIException as exc:
            self._error(f"dispatch {pid} to {fleet.ids[v]}: {exc}")
            return False
        return True

    def dispatch_deferred(self, fleet: _Fleet) -> None:
        """Send the taxis that became idle to the request they were assigned while busy."""
        import libsumo

        if not fleet.deferred:
            return
        idle = set(libsumo.vehicle.getTaxiFleet(0))
        for v, pid in list(fleet.deferred.items()):
            if fleet.ids[v] not in idle:
                continue
            del fleet.deferred[v]
            if not self._dispatch(fleet, v, pid):
                self.status[self.row_of[pid]] = "rejected"
                self.vehicle[self.row_of[pid]] = ""
                self._unassign(fleet, v, pid)

    def _unassign(self, fleet: _Fleet, v: int, pid: str) -> None:
        """Take ``pid`` off taxi ``v``'s plan and out of SUMO."""
        fleet.queue[v] = [p for p in fleet.queue[v] if p != pid]
        self._remove(pid)

    def _remove(self, pid: str) -> None:
        import libsumo

        try:
            libsumo.person.remove(pid)
        except libsumo.TraCIException as exc:
            self._error(f"remove {pid}: {exc}")

    def check_deadlines(self, fleet: _Fleet, now: float) -> None:
        """Cancel assigned requests not picked up by their deadline (pickup within ΔT_max)."""
        import libsumo

        while self.deadlines and self.deadlines[0][0] <= now:
            _, pid = heapq.heappop(self.deadlines)
            i = self.row_of[pid]
            if self.status[i] != "assigned":
                continue
            try:
                riding = libsumo.person.getVehicle(pid) != ""
            except libsumo.TraCIException:
                continue  # already delivered and gone
            if riding:
                continue
            v = fleet.row[self.vehicle[i]]
            if fleet.deferred.get(v) == pid:  # never reached SUMO's taxi
                del fleet.deferred[v]
                self.status[i] = "late"
                self._unassign(fleet, v, pid)
                continue
            if fleet.gone[v] or not self._exists(fleet.ids[v]):
                # removing a person whose taxi left the network crashes libsumo: it stays
                fleet.gone[v] = True
                self.status[i] = "stranded"
                continue
            self.status[i] = "late"
            # SUMO drops the cancelled stops and keeps the taxi's other customers
            self._unassign(fleet, v, pid)
            # no customer left in SUMO (at most a deferred request): park it in micro
            if fleet.queue[v] in ([], [fleet.deferred.get(v)]) and not self.cfg.meso:
                try:
                    self._park_ahead(fleet.ids[v])
                except libsumo.TraCIException as exc:
                    self._error(f"park {fleet.ids[v]}: {exc}")

    @staticmethod
    def _exists(vid: str) -> bool:
        import libsumo

        try:
            libsumo.vehicle.getRoadID(vid)
        except libsumo.TraCIException:
            return False
        return True

    def _park_ahead(self, vid: str) -> None:
        """A parking stop at the end of the next edge of a taxi whose only customer was
        cancelled: SUMO then idles it there (without, a taxi too close to its route's end to brake
        leaves the network)."""
        import libsumo

        if libsumo.vehicle.getLaneID(vid) == "":
            return  # parked at a stop: SUMO idles it there
        route, k = libsumo.vehicle.getRoute(vid), max(libsumo.vehicle.getRouteIndex(vid), 0)
        edge = route[min(k + 1, len(route) - 1)]
        if edge == libsumo.vehicle.getRoadID(vid) and k + 1 >= len(route):
            nxt = [c[0] for c in libsumo.lane.getLinks(libsumo.vehicle.getLaneID(vid))]
            if not nxt:
                return
            edge = libsumo.lane.getEdgeID(nxt[0])
            libsumo.vehicle.changeTarget(vid, edge)
        libsumo.vehicle.setStop(vid, edge, pos=libsumo.lane.getLength(f"{edge}_0"), flags=1)

    def _states(self) -> dict[str, int]:
        import libsumo

        state = {}
        for r in libsumo.person.getTaxiReservations(0):
            for p in r.persons:
                self.res_id[p] = r.id
                state[p] = r.state
        return state

    # --- rebalancing -------------------------------------------------------------------------
    def rebalance(self, fleet: _Fleet, now: float) -> None:

        idle = [
            i
            for i, q in enumerate(fleet.queue)
            if not q and fleet.free_s[i] <= now and not fleet.gone[i]
        ]
        idle = np.array(idle, dtype=np.int64)
        if len(idle) == 0:
            return
        movers, targets = self.ctl.rebalance(fleet.free_edge[idle])
        for m, tgt in zip(idle[movers], targets):
            if tgt != fleet.free_edge[m]:
                self._add_phantom(fleet, int(m), int(tgt), now)

    def _add_phantom(self, fleet: _Fleet, v: int, edge: int, now: float) -> None:
        """A placeholder ride from ``edge`` that sends taxi ``v`` there, to idle just after it."""
        pid = f"{PHANTOM}{self.n_phantom}"
        self.n_phantom += 1
        # the ride ends on the next edge: in meso, a ride that starts and ends in the same
        # segment never drops its person off, and the taxi leaves the network with it
        nxt = int(self.ctl.wait_next[edge])
        pos, arrival = 0.5 * self.net.length_m[edge], 0.5 * self.net.length_m[nxt]
        if not self._add_rider(pid, edge, pos, now, nxt, arrival):
            return
        self.dest[pid] = (nxt, arrival)
        self.phantom_pending.append((pid, v))
        fleet.queue[v].append(pid)
        crow_m = np.hypot(*(self.net.centroid_xy[edge] - self.net.centroid_xy[fleet.free_edge[v]]))
        pace = float(np.median(self.ctl.traveltime_s / self.net.length_m))
        fleet.free_s[v] = now + 1.4 * crow_m * pace
        fleet.free_edge[v], fleet.free_pos[v] = self.dest[pid]

    def dispatch_phantoms(self, fleet: _Fleet) -> None:
        """Send the taxis chosen for rebalancing, once SUMO lists their placeholder rides."""
        import libsumo

        if not self.phantom_pending:
            return
        self._states()
        for pid, v in self.phantom_pending:
            vid = fleet.ids[v]
            try:
                libsumo.vehicle.dispatchTaxi(vid, [self.res_id[pid]] * 2)
                self.phantom_active[pid] = (v, libsumo.vehicle.getDistance(vid))
                self.counts["rebalancing_moves"] += 1
            except (libsumo.TraCIException, KeyError) as exc:
                self._error(f"rebalance {vid}: {exc}")
                self._unassign(fleet, v, pid)
        self.phantom_pending = []

    def track_phantoms(self, fleet: _Fleet) -> None:
        """Repositioning distance: from the rebalancing order until the placeholder boards."""
        import libsumo

        for pid, (v, start_m) in list(self.phantom_active.items()):
            try:
                done = libsumo.person.getVehicle(pid) != ""
            except libsumo.TraCIException:
                done = True
            if done:
                self.reposition_m[v] += libsumo.vehicle.getDistance(fleet.ids[v]) - start_m
                del self.phantom_active[pid]


def _router_vehicle(fleet: _Fleet) -> str | None:
    """A taxi in the network, through which the rerouting engine's edge times are set."""
    import libsumo

    present = set(libsumo.vehicle.getIDList())
    return next((v for v in fleet.ids if v in present), None)


def simulate(
    network: Network,
    requests: pd.DataFrame,
    route_matrix: sp.csr_matrix,
    config: SimulationConfig,
    traveltimes: TravelTimes | None = None,
    out_dir: str | Path | None = None,
    progress: bool = False,
) -> SimulationResult:
    """Run the fleet on the requests and compute its KPIs.

    Parameters
    ----------
    network
        The loaded network (its ``path`` is given to SUMO).
    requests, route_matrix
        From :func:`sumo_scaling.requests.build_requests`.
    config
        Fleet size, simulated time, operator and SUMO mode.
    traveltimes
        Edge travel times per period (a weight file); ``None``: free flow.
    out_dir
        Where to write ``kpis.json``, ``requests.parquet``, ``vehicles.parquet``, ``timing.json``
        and SUMO's ``tripinfo.xml``; a temporary directory if not given.
    progress
        Show a progress bar of simulated time.

    Notes
    -----
    An interrupted run (Ctrl-C or an error) still writes what it has, with ``complete`` false.
    """
    import tempfile

    import libsumo

    config = config.validated()
    traveltimes = traveltimes or TravelTimes.free_flow(network)
    clock = time.perf_counter()
    tmp = None
    if out_dir is None:
        tmp = tempfile.TemporaryDirectory(prefix="sumo-scaling-sim-")
        out = Path(tmp.name)
    else:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
    work = out / ".sumo"
    work.mkdir(exist_ok=True)
    tripinfo_tmp = work / "tripinfo.xml"
    run = _Run(network, requests, route_matrix, config, traveltimes)
    begin, end, batch_s = config.begin_s, config.end_s, config.operator.batch_s
    complete, failure = True, ""
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(
            total=int(end - begin), desc=f"simulate {traveltimes.name}", unit=" s", leave=False
        )
    least_s = traveltimes.least(begin, end, network)
    landmarks = write_landmarks(network, work / "landmarks.txt", least_s, run.ctl.served_edge)
    start_sumo(network, work, config, tripinfo_tmp, landmarks)
    sim_end = begin
    try:
        fleet = run.insert_fleet()
        changes = set(traveltimes.changes(begin, end))
        tt = traveltimes.at(begin, network)
        run.ctl.set_traveltimes(tt)
        apply_traveltimes(network, tt, config.speed_correction)
        new = run.add_persons(begin + batch_s)
        next_batch, next_rebalance = begin + batch_s, begin + config.operator.rebalance_s
        t = begin
        while t < end:
            t += 1.0
            libsumo.simulationStep(t)
            if bar is not None:
                bar.update(1)
            # the first step inserted the taxis and started SUMO's router: its times now
            if t in changes or t == begin + 1.0:
                tt = traveltimes.at(t, network)
                run.ctl.set_traveltimes(tt)
                apply_traveltimes(network, tt, config.speed_correction, _router_vehicle(fleet))
            run.dispatch_phantoms(fleet)
            run.check_deadlines(fleet, t)
            if run.phantom_active:
                run.track_phantoms(fleet)
            if t >= next_batch:
                run.batch(fleet, t, new)
                new = run.add_persons(t + batch_s)
                next_batch += batch_s
            run.dispatch_deferred(fleet)
            if t >= next_rebalance:
                run.rebalance(fleet, t)
                next_rebalance += config.operator.rebalance_s
        sim_end = t
    except KeyboardInterrupt:
        complete, failure, sim_end = False, "interrupted", libsumo.simulation.getTime()
    except (libsumo.TraCIException, libsumo.FatalTraCIError) as exc:
        complete, failure, sim_end = False, f"libsumo: {exc}", libsumo.simulation.getTime()
    except BaseException:
        libsumo.close()
        raise
    finally:
        if bar is not None:
            bar.close()
    try:
        libsumo.close()
    except Exception as exc:  # noqa: BLE001 - closing must not hide the results
        run._error(f"close: {exc}")
    if landmarks is not None:
        landmarks.unlink(missing_ok=True)
    wall = time.perf_counter() - clock
    result = summarise(run, tripinfo_tmp, work / "statistics.xml", sim_end, complete, failure)
    result.wall_s = wall
    result.written = write_results(result, out, tripinfo_tmp, traveltimes.name)
    if tmp is not None:
        tmp.cleanup()
        result.written = {}
    return result


def read_tripinfo(path: Path) -> tuple[pd.DataFrame, pd.DataFrame]:
    """SUMO's tripinfo: taxi vehicles (distance, customers) and person rides."""
    vehicles, rides = [], []
    for _, el in ET.iterparse(path, events=("end",)):
        if el.tag == "tripinfo":
            taxi = el.find("taxi")
            vehicles.append(
                {
                    "vehicle": el.get("id"),
                    "arrival_s": float(el.get("arrival")),
                    "driven_m": float(el.get("routeLength")),
                    "customers": int(taxi.get("customers")) if taxi is not None else 0,
                    "occupied_m": float(taxi.get("occupiedDistance")) if taxi is not None else 0.0,
                }
            )
            el.clear()
        elif el.tag == "personinfo":
            ride = el.find("ride")
            if ride is not None:
                rides.append(
                    {
                        "person": el.get("id"),
                        "request_time_s": float(el.get("depart")),
                        "vehicle": ride.get("vehicle"),
                        "wait_s": float(ride.get("waitingTime")),
                        "pickup_s": float(ride.get("depart")),
                        "dropoff_s": float(ride.get("arrival")),
                        "ride_m": float(ride.get("routeLength")),
                    }
                )
            el.clear()
    return pd.DataFrame(vehicles), pd.DataFrame(rides)


def occupied_m(taxis: pd.DataFrame, rides: pd.DataFrame, fleet_ids: list[str]) -> np.ndarray:
    """Distance each taxi drove with a customer: the taxi device's occupied distance less the
    placeholder rides of rebalancing."""
    if taxis.empty:
        return np.zeros(len(fleet_ids))
    occ = taxis.set_index("vehicle").occupied_m.reindex(fleet_ids).fillna(0.0)
    ph = rides[rides.person.str.startswith(PHANTOM) & (rides.ride_m > 0)]
    occ = occ - ph.groupby("vehicle").ride_m.sum().reindex(fleet_ids).fillna(0.0)
    return np.maximum(occ.to_numpy(), 0.0)


def _teleports(path: Path) -> int:
    if not path.is_file():
        return 0
    for _, el in ET.iterparse(path, events=("end",)):
        if el.tag == "teleports":
            return int(el.get("total", 0))
    return 0


def profit(
    op: OperatorParams, served: int, occupied_m: float, driven_m: float, fleet: int, days: float
) -> float:
    """Fares minus distance and fleet costs, the paper's formula."""
    fares = op.fare_per_request * served + op.fare_per_km * occupied_m / 1000.0
    return fares - op.cost_per_km * driven_m / 1000.0 - op.cost_per_vehicle_day * fleet * days


def summarise(run: _Run, tripinfo: Path, statistics: Path, sim_end, complete, failure):
    cfg, req = run.cfg, run.req
    try:
        veh, rides = read_tripinfo(tripinfo)
    except (ET.ParseError, FileNotFoundError) as exc:
        veh, rides = pd.DataFrame(), pd.DataFrame()
        complete, failure = False, failure or f"tripinfo unreadable: {exc}"
    if rides.empty:
        rides = pd.DataFrame(
            columns=[
                "person",
                "request_time_s",
                "vehicle",
                "wait_s",
                "pickup_s",
                "dropoff_s",
                "ride_m",
            ]
        )
    real = rides[~rides.person.str.startswith(PHANTOM)].set_index("person")
    table = req[["request_id", "request_time_s", "distance_m"]].copy()
    table["origin_edge"] = run.net.edge_id[req.origin.to_numpy()].astype(str)
    table["destination_edge"] = run.net.edge_id[req.destination.to_numpy()].astype(str)
    status = run.status.copy()
    r = real.reindex(table.request_id)
    picked = r.vehicle.notna().to_numpy() & (r.vehicle.fillna("NULL") != "NULL").to_numpy()
    picked &= (r.pickup_s.fillna(-1) >= 0).to_numpy()
    delivered = picked & (r.dropoff_s.fillna(-1) >= 0).to_numpy()
    status = np.where(delivered, "served", status)
    status = np.where(picked & ~delivered, "on_board_at_end", status)
    status = np.where(status == "assigned", "assigned_at_end", status)
    status = np.where(status == "pending", "not_requested_before_end", status)
    table["status"] = status.astype(str)
    table["vehicle"] = run.vehicle.astype(str)
    for col in ("wait_s", "pickup_s", "dropoff_s", "ride_m"):
        table[col] = np.where(picked, r[col].to_numpy(float), np.nan)
    n_requested = int((table.status != "not_requested_before_end").sum())
    served = int(delivered.sum())
    fleet_ids = [f"taxi{i}" for i in range(cfg.fleet)]
    taxis = veh.set_index("vehicle").reindex(fleet_ids) if not veh.empty else None
    driven = taxis.driven_m.fillna(0).to_numpy() if taxis is not None else np.zeros(cfg.fleet)
    by_vehicle = real[real.vehicle.isin(fleet_ids)].groupby("vehicle")
    occupied = occupied_m(veh, rides, fleet_ids)
    served_rides = real[(real.pickup_s >= 0) & (real.dropoff_s >= 0)]
    occupied_time = (
        (served_rides.dropoff_s - served_rides.pickup_s)
        .groupby(served_rides.vehicle)
        .sum()
        .reindex(fleet_ids)
        .fillna(0)
        .to_numpy()
    )
    vehicles = pd.DataFrame(
        {
            "vehicle": fleet_ids,
            "driven_m": driven,
            "occupied_m": occupied,
            "repositioning_m": run.reposition_m,
            "occupied_time_s": occupied_time,
            "customers": by_vehicle.size().reindex(fleet_ids).fillna(0).astype(int).to_numpy(),
        }
    )
    left = int((taxis.arrival_s.fillna(-1) >= 0).sum()) if taxis is not None else 0
    duration = float(sim_end - cfg.begin_s)
    days = duration / DAY_S
    wait = table.wait_s[table.status == "served"].to_numpy()
    counts = Counter(table.status)
    kpis = {
        "complete": bool(complete),
        "failure": failure,
        "network": run.tt.name,
        "fleet": cfg.fleet,
        "mode": "meso" if cfg.meso else "micro",
        "simulated_s": duration,
        "requests": n_requested,
        "served": served,
        "served_share": round(served / n_requested, 6) if n_requested else 0.0,
        "rejected": int(counts["rejected"]),
        "late_cancelled": int(counts["late"]),
        "unroutable": int(counts["unroutable"]),
        "on_board_at_end": int(counts["on_board_at_end"]),
        "assigned_at_end": int(counts["assigned_at_end"]),
        "lost_in_sumo": int(counts["lost_in_sumo"]),
        "stranded": int(counts["stranded"]),
        "profit_usd": round(
            profit(cfg.operator, served, occupied.sum(), driven.sum(), cfg.fleet, days), 4
        ),
        "waiting_s": {
            "mean": _round(np.mean(wait)) if len(wait) else None,
            "median": _round(np.median(wait)) if len(wait) else None,
            "p90": _round(np.percentile(wait, 90)) if len(wait) else None,
            "max": _round(np.max(wait)) if len(wait) else None,
        },
        "km": {
            "driven": _round(driven.sum() / 1000.0),
            "occupied": _round(occupied.sum() / 1000.0),
            "empty": _round((driven.sum() - occupied.sum()) / 1000.0),
            "repositioning": _round(run.reposition_m.sum() / 1000.0),
        },
        "utilisation": _round(occupied_time.sum() / (cfg.fleet * duration)) if duration else 0.0,
        "rebalancing_moves": int(run.counts["rebalancing_moves"]),
        "teleports": _teleports(statistics),
        "taxis_left_network": left,
        "libsumo_errors": int(run.counts["libsumo_errors"]),
        "libsumo_error_messages": run.errors,
        "config": asdict(cfg),
    }
    return SimulationResult(kpis, table, vehicles, 0.0)


def _round(v: float, nd: int = 4) -> float:
    return round(float(v), nd)


def write_results(result: SimulationResult, out: Path, tripinfo_tmp: Path, name: str) -> dict:
    written = {
        "kpis": write_text_atomic(out / "kpis.json", json.dumps(result.kpis, indent=2) + "\n"),
        "requests": write_table(out / "requests.parquet", result.requests),
        "vehicles": write_table(out / "vehicles.parquet", result.vehicles),
        "timing": write_text_atomic(
            out / "timing.json",
            json.dumps(
                {
                    "wall_s": round(result.wall_s, 3),
                    "real_time_factor": round(result.kpis["simulated_s"] / result.wall_s, 2)
                    if result.wall_s
                    else None,
                },
                indent=2,
            )
            + "\n",
        ),
    }
    if tripinfo_tmp.is_file():
        os.replace(tripinfo_tmp, out / "tripinfo.xml")
        written["tripinfo"] = out / "tripinfo.xml"
        result.tripinfo = out / "tripinfo.xml"
    return written
