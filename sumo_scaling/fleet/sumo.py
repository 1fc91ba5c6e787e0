"""The SUMO side of a fleet run: libsumo started headless with the taxi device under TraCI
dispatch, each period's edge times, the landmark table, and the calls the operator makes."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..core.errors import InputError
from ..core.files import write_text_atomic
from ..core.network import Network, sumo_binary
from .operator import FleetController
from .signals import write_signals

if TYPE_CHECKING:
    from .config import SimulationConfig


#: SUMO's reservation states new (1) and retrieved (2): not yet assigned to a taxi.
OPEN_RESERVATIONS = 1 | 2


def _vtype_file(path: Path, config: SimulationConfig) -> Path:
    sigma = f'sigma="{config.driver_sigma:g}"'
    path.write_text(
        "<additional>\n"
        f'    <vType id="taxi" vClass="passenger" personCapacity="1" speedDev="0" {sigma}>\n'
        '        <param key="has.taxi.device" value="true"/>\n'
        '        <param key="has.rerouting.device" value="true"/>\n'
        f'        <param key="device.taxi.pickUpDuration" value="{config.pickup_duration_s}"/>\n'
        f'        <param key="device.taxi.dropOffDuration" value="{config.dropoff_duration_s}"/>\n'
        "    </vType>\n"
        f'    <vType id="replay" vClass="passenger" speedDev="0" {sigma}/>\n'
        "</additional>\n"
    )
    return path


def start_sumo(
    network: Network,
    work: Path,
    config: SimulationConfig,
    tripinfo: Path,
    landmarks: Path | None = None,
    extra_args: Sequence[str] = (),
) -> None:
    """Start libsumo headless with the taxi device under TraCI dispatch.

    With ``landmarks`` (from :func:`write_landmarks`), taxis route with SUMO's landmark A*
    (ALT), which SUMO loads when it inserts the first taxi. In micro the signals run the
    programs of ``config.signals``. ``extra_args`` are added to SUMO's command line.
    """
    import libsumo

    additional = [_vtype_file(work / "types.add.xml", config)]
    if not config.meso:
        signals = write_signals(work / "signals.add.xml", network, config.signals)
        additional += [signals] if signals is not None else []
    args = [
        sumo_binary("sumo"),
        "-n",
        str(network.path),
        "-a",
        ",".join(map(str, additional)),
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
        # taxis route on the edges' speeds (set per period), not on SUMO's measured mean speeds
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
        args += ["--mesosim", "--meso-edgelength", f"{config.meso_segment_m:g}"]
    if landmarks is not None:
        args += ["--astar.landmark-distances", str(landmarks)]
    libsumo.start([*args, *extra_args])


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
    graph = network.time_graph(least_s)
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


def sumo_message(work: Path, exc: Exception) -> str:
    """SUMO's first error in the run's log under ``work``, else the exception's text."""
    log = work / "sumo-messages.log"
    lines = log.read_text(errors="replace").splitlines() if log.is_file() else []
    first = next((ln.strip() for ln in lines if ln.strip()), "")
    return first or str(exc).strip() or type(exc).__name__


def set_edge_speeds(network: Network, speed_mps: np.ndarray) -> None:
    """The speed every edge's lanes are driven at."""
    import libsumo

    for e, v in zip(network.edge_id, speed_mps.tolist()):
        libsumo.edge.setMaxSpeed(e, v)


def apply_traveltimes(
    network: Network,
    traveltime_s: np.ndarray,
    drive_s: np.ndarray,
    router_vehicle: str | None = None,
) -> None:
    """Routing times (``traveltime_s``) of every edge for the current period, and the speeds
    that drive each edge in ``drive_s``.

    Taxis route with SUMO's rerouting engine, which keeps its own edge times: with
    ``router_vehicle`` (any vehicle with a rerouting device) they are set too.
    """
    import libsumo

    for e, tt in zip(network.edge_id, traveltime_s.tolist()):
        libsumo.edge.adaptTraveltime(e, tt)
        if router_vehicle is not None:
            libsumo.vehicle.setParameter(router_vehicle, f"device.rerouting.edge:{e}", str(tt))
    set_edge_speeds(network, network.length_m / drive_s)


def taxi_ids(fleet: int) -> list[str]:
    """The SUMO ids of a fleet's taxis."""
    return [f"taxi{i}" for i in range(fleet)]


def _draw_start_edges(
    rng: np.random.Generator, edges: np.ndarray, weight: np.ndarray, room: np.ndarray, n: int
) -> np.ndarray:
    """``n`` edges drawn from ``edges`` by ``weight``, none more often than its ``room``: the
    draws beyond an edge's room are drawn again among the edges with room left."""
    drawn = rng.choice(len(edges), size=n, p=weight / weight.sum())
    while True:
        # the k-th draw of an edge is beyond its room when k >= room
        order = np.argsort(drawn, kind="stable")
        first = np.searchsorted(drawn[order], drawn[order], side="left")
        beyond = order[np.arange(n) - first >= room[drawn[order]]]
        if len(beyond) == 0:
            return edges[drawn]
        left = room - np.bincount(np.delete(drawn, beyond), minlength=len(edges))
        w = np.where(left > 0, weight, 0.0)
        drawn[beyond] = rng.choice(len(edges), size=len(beyond), p=w / w.sum())


class ErrorLog:
    """libsumo errors of a run: a count and the first ``keep`` messages."""

    def __init__(self, keep: int = 20):
        self.count, self.messages, self.keep = 0, [], keep

    def add(self, message: str) -> None:
        self.count += 1
        if len(self.messages) < self.keep:
            self.messages.append(message)


class SumoTaxis:
    """The libsumo calls of the operator: taxis, persons, reservations; errors are logged."""

    def __init__(self, network: Network, errors: ErrorLog):
        self.net, self.errors = network, errors
        self.reservation: dict[str, str] = {}  # person -> reservation id
        # vehicle -> its route's edge rows, until a call of ours may change that route
        self._routes: dict[str, np.ndarray] = {}

    def insert_fleet(
        self, ctl: FleetController, fleet: int, meso: bool, seed: int
    ) -> tuple[list[str], np.ndarray, np.ndarray]:
        """``fleet`` taxis on served edges drawn by length, each parked at a stop; returns their
        ids and the edge and position where each waits."""
        import libsumo

        rng = np.random.default_rng(seed)
        served = ctl.start_edges(meso)
        if len(served) == 0:
            raise InputError(f"{self.net.path}: no connected edge long enough for taxis")
        room = ctl.start_room(served)
        edge = _draw_start_edges(rng, served, self.net.length_m[served], room, fleet)
        pos = self.net.length_m[edge] * rng.uniform(0.1, 0.9, fleet)
        # meso places a vehicle at the start of its first segment; a taxi whose first stop is on
        # that edge in a run beginning at time 0 never leaves it: it waits on the next edge
        wait = ctl.wait_next[edge] if meso else edge
        if meso:
            pos[:] = 0.0
        ids = taxi_ids(fleet)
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
                self.errors.add(f"{vid}: no lane of {wid} to wait on")
        return ids, wait, np.where(wait == edge, pos, self.net.length_m[wait])

    def add_rider(
        self, pid: str, edge: int, pos: float, depart: float, to: int, arrival: float
    ) -> bool:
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
            self.errors.add(f"person {pid}: {exc}")
            return False
        return True

    def reservations(self) -> dict[str, int]:
        """SUMO's state of every open reservation's person (1 new, 2 retrieved).

        Only open reservations are asked for. SUMO keeps an assigned reservation whose person it
        removed itself (a taxi removed at a jam teleport beyond its route's end takes its
        customer along, SUMO #16268), and reading that person ends libsumo with
        ``std::bad_alloc``; SUMO checks the state filter before it reads a reservation's
        persons.
        """
        import libsumo

        state = {}
        for r in libsumo.person.getTaxiReservations(OPEN_RESERVATIONS):
            for p in r.persons:
                self.reservation[p] = r.id
                state[p] = r.state
        return state

    @staticmethod
    def persons() -> set[str]:
        """The persons in SUMO now (waiting or riding)."""
        import libsumo

        return set(libsumo.person.getIDList())

    def dispatch(self, vid: str, pid: str, what: str) -> bool:
        """Send taxi ``vid`` to pick up and drop off ``pid``; False (logged) if SUMO refuses."""
        import libsumo

        self.route_changed(vid)
        try:
            libsumo.vehicle.dispatchTaxi(vid, [self.reservation[pid]] * 2)
        except (libsumo.TraCIException, KeyError) as exc:
            self.errors.add(f"{what}: {exc}")
            return False
        return True

    def remove_person(self, pid: str) -> None:
        import libsumo

        try:
            libsumo.person.remove(pid)
        except libsumo.TraCIException as exc:
            self.errors.add(f"remove {pid}: {exc}")

    @staticmethod
    def riding(pid: str) -> bool | None:
        """Whether ``pid`` is in a vehicle (None: no longer in SUMO)."""
        import libsumo

        try:
            return libsumo.person.getVehicle(pid) != ""
        except libsumo.TraCIException:
            return None

    def route_ahead(self, vid: str, to: int) -> tuple[np.ndarray, float] | None:
        """The edges taxi ``vid`` still drives up to edge ``to`` (rows, from its current edge,
        to the last time its route passes ``to``) and its position on the first; None where it
        is not on a normal edge of its route or its route does not pass ``to``."""
        import libsumo

        try:
            k = libsumo.vehicle.getRouteIndex(vid)
            road = libsumo.vehicle.getRoadID(vid)
            if k < 0 or road.startswith(":"):
                return None
            route = self._route_rows(vid)
            if k >= len(route) or route[k] != self.net.index([road])[0]:
                self.route_changed(vid)  # changed by SUMO itself
                route = self._route_rows(vid)
            route = route[k:]
            pos = libsumo.vehicle.getLanePosition(vid)
        except (libsumo.TraCIException, KeyError):
            return None
        at = np.flatnonzero(route == to)
        return (route[: at[-1] + 1], pos) if len(at) else None

    def _route_rows(self, vid: str) -> np.ndarray:
        """Edge rows of a vehicle's route, asked of SUMO again after :meth:`route_changed`
        (a taxi's route grows by every edge it drove, so asking is costly)."""
        import libsumo

        rows = self._routes.get(vid)
        if rows is None:
            rows = self._routes[vid] = self.net.index(libsumo.vehicle.getRoute(vid))
        return rows

    def route_changed(self, vid: str) -> None:
        """A call that may have changed the route of ``vid`` (a dispatch, a cancelled
        customer, a new target)."""
        self._routes.pop(vid, None)

    @staticmethod
    def exists(vid: str) -> bool:
        import libsumo

        try:
            libsumo.vehicle.getRoadID(vid)
        except libsumo.TraCIException:
            return False
        return True

    def park_ahead(self, vid: str) -> None:
        """A parking stop at the end of the next edge of a taxi whose only customer was
        cancelled: SUMO then idles it there (without, a taxi too close to its route's end to brake
        leaves the network)."""
        import libsumo

        self.route_changed(vid)
        try:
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
        except libsumo.TraCIException as exc:
            self.errors.add(f"park {vid}: {exc}")

    def router_vehicle(self, ids: list[str]) -> str | None:
        """A taxi in the network, through which the rerouting engine's edge times are set."""
        import libsumo

        present = set(libsumo.vehicle.getIDList())
        return next((v for v in ids if v in present), None)
