"""Rebalancing: idle taxis beyond their region's even share are sent to regions short of taxis.

A move is a ride of a placeholder person from the target to the edge after it (the only way to
move an idle taxi that works in meso too); its distance counts as repositioning.
"""

from __future__ import annotations

import numpy as np

from .ledger import FleetState, RequestLedger
from .operator import FleetController
from .sumo import SumoTaxis

PHANTOM = "rebalance:"


class Rebalancer:
    """Placeholder rides of rebalancing, from the order until the placeholder boards."""

    def __init__(
        self, ledger: RequestLedger, fleet: FleetState, ctl: FleetController, sumo: SumoTaxis
    ):
        self.ledger, self.fleet, self.ctl, self.sumo = ledger, fleet, ctl, sumo
        self.pending: list[tuple[str, int]] = []
        self.active: dict[str, tuple[int, float]] = {}
        self.reposition_m = np.zeros(len(fleet.ids))
        self.moves = 0
        self._n = 0

    def rebalance(self, now: float) -> None:
        idle = self.fleet.idle(now)
        if len(idle) == 0:
            return
        movers, targets = self.ctl.rebalance(self.fleet.free_edge[idle])
        for m, tgt in zip(idle[movers], targets):
            if tgt != self.fleet.free_edge[m]:
                self._order(int(m), int(tgt), now)

    def _order(self, v: int, edge: int, now: float) -> None:
        """A placeholder ride from ``edge`` that sends taxi ``v`` there, to idle just after it."""
        net, fleet = self.ctl.network, self.fleet
        pid = f"{PHANTOM}{self._n}"
        self._n += 1
        # the ride ends on the next edge: in meso, a ride that starts and ends in the same
        # segment never drops its person off, and the taxi leaves the network with it
        nxt = int(self.ctl.wait_next[edge])
        pos, arrival = 0.5 * net.length_m[edge], 0.5 * net.length_m[nxt]
        if not self.sumo.add_rider(pid, edge, pos, now, nxt, arrival):
            return
        self.ledger.dest[pid] = (nxt, arrival)
        self.pending.append((pid, v))
        fleet.queue[v].append(pid)
        crow_m = np.hypot(*(net.centroid_xy[edge] - net.centroid_xy[fleet.free_edge[v]]))
        pace = float(np.median(self.ctl.traveltime_s / net.length_m))
        fleet.free_s[v] = now + 1.4 * crow_m * pace
        fleet.free_edge[v], fleet.free_pos[v] = self.ledger.dest[pid]

    def dispatch(self) -> None:
        """Send the taxis chosen for rebalancing, once SUMO lists their placeholder rides."""
        import libsumo

        if not self.pending:
            return
        self.sumo.reservations()
        for pid, v in self.pending:
            vid = self.fleet.ids[v]
            if self.sumo.dispatch(vid, pid, f"rebalance {vid}"):
                self.active[pid] = (v, libsumo.vehicle.getDistance(vid))
                self.moves += 1
            else:
                self.fleet.drop(v, pid)
                self.sumo.remove_person(pid)
        self.pending = []

    def track(self) -> None:
        """Repositioning distance: from the rebalancing order until the placeholder boards."""
        import libsumo

        for pid, (v, start_m) in list(self.active.items()):
            if self.sumo.riding(pid) is not False:
                self.reposition_m[v] += libsumo.vehicle.getDistance(self.fleet.ids[v]) - start_m
                del self.active[pid]
