"""The operator's dispatching: every batch assigns waiting requests to taxis, a request assigned
to a busy taxi waits for it, and a request not picked up by its deadline is cancelled."""

from __future__ import annotations

import heapq

import numpy as np
import scipy.sparse as sp

from .lateness import PickupLateness
from .ledger import FleetState, RequestLedger, RequestState
from .operator import FleetController
from .sumo import SumoTaxis

#: How early before its planned time a pickup is first looked for.
EARLY_S = 60.0


class Dispatcher:
    """Batch assignment, deferred dispatch and pickup deadlines (ΔT_max)."""

    def __init__(
        self,
        ledger: RequestLedger,
        fleet: FleetState,
        ctl: FleetController,
        sumo: SumoTaxis,
        route_matrix: sp.csr_matrix,
        config,
    ):
        self.ledger, self.fleet, self.ctl, self.sumo = ledger, fleet, ctl, sumo
        self.route = route_matrix
        self.cfg = config
        self.deadlines: list[tuple[float, str]] = []
        self.lateness = PickupLateness(config.operator.pickup_quantile, config.first_margin_s)

    def refresh(self, now: float) -> dict[str, int]:
        """Sync open reservations, taxis' open persons and idle taxis with SUMO; returns the
        state of each person with an open reservation."""
        import libsumo

        fleet = self.fleet
        state = self.sumo.reservations()
        alive = set(libsumo.vehicle.getTaxiFleet(-1))
        fleet.gone |= np.array([v not in alive for v in fleet.ids])
        persons = self.sumo.persons()  # open, assigned or riding; not delivered or removed
        for i, q in enumerate(fleet.queue):
            if q:
                fleet.queue[i] = [p for p in q if p in persons]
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
            fleet.free_edge[i] = self.ctl.network.index([edge])[0]
            fleet.free_pos[i] = min(
                libsumo.vehicle.getLanePosition(vid), self.ctl.network.length_m[fleet.free_edge[i]]
            )
        self._track_busy(now)
        return state

    def _track_busy(self, now: float) -> None:
        """When each taxi serving one person will be free: its route ahead in SUMO to the
        drop-off, at the operator's edge times, and the stops left."""
        fleet, cfg = self.fleet, self.cfg
        taxis, routes, pos, end, stops = [], [], [], [], []
        for v, q in enumerate(fleet.queue):
            if len(q) != 1 or v in fleet.deferred or fleet.gone[v]:
                continue
            dest, dest_pos = self.ledger.dest[q[0]]
            ahead = self.sumo.route_ahead(fleet.ids[v], dest)
            if ahead is None:
                continue
            taxis.append(v)
            routes.append(ahead[0])
            pos.append(ahead[1])
            end.append(dest_pos)
            riding = self.sumo.riding(q[0])
            stops.append(cfg.dropoff_duration_s + (0.0 if riding else cfg.pickup_duration_s))
        drive_s = self.ctl.route_times_s(routes, np.array(pos), np.array(end))
        fleet.free_s[taxis] = now + drive_s + np.array(stops)

    def batch(self, now: float, new: list[int]) -> list[int]:
        """Assign the batch's waiting requests ``new`` (ledger rows); the rest are rejected.
        Returns the rows SUMO has not yet made a reservation of, as their person departs in the
        next step (a request time within a millisecond of ``now``): they go to the next batch."""
        ledger, fleet = self.ledger, self.fleet
        request_s = ledger.request_time_s
        departs = np.round(request_s[new], 3) >= now
        later = [i for i, d in zip(new, departs) if d]
        new = [i for i, d in zip(new, departs) if not d]
        state = self.refresh(now)
        waiting = [i for i in new if state.get(ledger.pid(i), 0) in (1, 2)]
        for i in new:
            if ledger.status[i] == RequestState.PENDING and i not in waiting:
                ledger.status[i] = RequestState.LOST_IN_SUMO
        open_n = np.array([len(q) for q in fleet.queue])
        avail = np.flatnonzero((open_n < self.cfg.max_open_per_vehicle) & ~fleet.gone)
        assigned: set[int] = set()
        if waiting and len(avail):
            rows = np.array(waiting)
            max_wait_s = self.cfg.operator.max_wait_s
            budget = request_s[rows] + max_wait_s - now - self.lateness.margin_s(now)
            result = self.ctl.assign(
                ledger.origin[rows],
                ledger.origin_pos_m[rows],
                ledger.req.distance_m.to_numpy()[rows],
                budget,
                fleet.free_edge[avail],
                fleet.free_pos[avail],
                np.maximum(fleet.free_s[avail] - now, 0.0),
                open_n[avail] > 0,
            )
            od_s = self.route[rows[result.request]] @ self.ctl.traveltime_s
            for k, (ri, vi) in enumerate(zip(result.request, result.vehicle)):
                i, v = int(rows[ri]), int(avail[vi])
                pid = ledger.pid(i)
                busy = bool(fleet.queue[v])
                if busy or self._dispatch(v, pid):
                    fleet.queue[v].append(pid)
                    if busy:
                        fleet.deferred[v] = pid
                    assigned.add(i)
                    pickup_at = max(now, fleet.free_s[v]) + result.pickup_s[k]
                    dropoff_at = pickup_at + self.cfg.pickup_duration_s + od_s[k]
                    ledger.assign(i, fleet.ids[v], now, pickup_at, dropoff_at, busy)
                    if not busy:
                        self.lateness.expect(pid, pickup_at)
                    fleet.free_s[v] = dropoff_at + self.cfg.dropoff_duration_s
                    fleet.free_edge[v], fleet.free_pos[v] = ledger.dest[pid]
                    deadline = request_s[i] + max_wait_s
                    heapq.heappush(self.deadlines, (deadline, pid))
        for i in waiting:
            if i not in assigned:
                ledger.status[i] = RequestState.REJECTED
                self.sumo.remove_person(ledger.pid(i))
        return later

    def watch_pickups(self, now: float) -> None:
        """Record how late against plan each dispatched pickup comes (one earlier than a
        minute before its planned time counts as a minute early)."""
        ledger = self.ledger
        for pid in self.lateness.due(now + EARLY_S):
            riding = self.sumo.riding(pid)
            if riding:
                self.lateness.record(pid, now)
            elif riding is None or ledger.status[ledger.row_of[pid]] != RequestState.ASSIGNED:
                self.lateness.forget(pid)

    def _dispatch(self, v: int, pid: str) -> bool:
        vid = self.fleet.ids[v]
        return self.sumo.dispatch(vid, pid, f"dispatch {pid} to {vid}")

    def _cancel(self, v: int, pid: str) -> None:
        """Take ``pid`` off taxi ``v``'s plan and out of SUMO."""
        self.fleet.drop(v, pid)
        self.sumo.remove_person(pid)
        self.sumo.route_changed(self.fleet.ids[v])

    def dispatch_deferred(self) -> None:
        """Send the taxis that became idle to the request they were assigned while busy."""
        import libsumo

        fleet = self.fleet
        if not fleet.deferred:
            return
        idle = set(libsumo.vehicle.getTaxiFleet(0))
        for v, pid in list(fleet.deferred.items()):
            if fleet.ids[v] not in idle:
                continue
            del fleet.deferred[v]
            if self._dispatch(v, pid):
                self.lateness.expect(pid, self.ledger.planned_pickup_s[self.ledger.row_of[pid]])
            else:
                self.ledger.unassign(self.ledger.row_of[pid], RequestState.REJECTED)
                self._cancel(v, pid)

    def check_deadlines(self, now: float) -> None:
        """Cancel assigned requests not picked up by their deadline (pickup within ΔT_max)."""
        ledger, fleet = self.ledger, self.fleet
        while self.deadlines and self.deadlines[0][0] <= now:
            _, pid = heapq.heappop(self.deadlines)
            i = ledger.row_of[pid]
            if ledger.status[i] != RequestState.ASSIGNED:
                continue
            riding = self.sumo.riding(pid)
            if riding is None or riding:
                continue  # on board, or already delivered and gone
            v = fleet.row[ledger.vehicle[i]]
            if fleet.deferred.get(v) == pid:  # never reached SUMO's taxi
                del fleet.deferred[v]
                ledger.status[i] = RequestState.LATE
                self._cancel(v, pid)
                continue
            if fleet.gone[v] or not self.sumo.exists(fleet.ids[v]):
                # removing a person whose taxi left the network crashes libsumo: it stays
                fleet.gone[v] = True
                ledger.status[i] = RequestState.STRANDED
                continue
            ledger.status[i] = RequestState.LATE
            self.lateness.record(pid, now)  # at least this late
            # SUMO drops the cancelled stops and keeps the taxi's other customers
            self._cancel(v, pid)
            # no customer left in SUMO (at most a deferred request): park it in micro
            if fleet.queue[v] in ([], [fleet.deferred.get(v)]) and not self.cfg.meso:
                self.sumo.park_ahead(fleet.ids[v])
