"""What the operator knows: every request's state and taxi, and each taxi's plan."""

from __future__ import annotations

from enum import Enum

import numpy as np
import pandas as pd

from .sumo import SumoTaxis


class RequestState(str, Enum):
    """A request's state; the value is what ``requests.parquet`` says."""

    PENDING = "pending"  # not yet requested
    ASSIGNED = "assigned"
    REJECTED = "rejected"  # no taxi could reach it in time, or SUMO refused the dispatch
    LATE = "late"  # its taxi did not pick it up within ΔT_max
    UNROUTABLE = "unroutable"
    LOST_IN_SUMO = "lost_in_sumo"  # SUMO listed no reservation for it
    STRANDED = "stranded"  # its taxi left the network before the pickup
    SERVED = "served"
    ON_BOARD_AT_END = "on_board_at_end"
    ASSIGNED_AT_END = "assigned_at_end"
    NOT_REQUESTED_BEFORE_END = "not_requested_before_end"


class RequestLedger:
    """Requests (rows of ``requests``) with their state, taxi and destination."""

    def __init__(self, requests: pd.DataFrame):
        self.req = requests
        n = len(requests)
        self.status = np.array([RequestState.PENDING] * n, dtype=object)
        self.vehicle = np.array([""] * n, dtype=object)
        self.assigned_s = np.full(n, np.nan)
        self.planned_pickup_s = np.full(n, np.nan)  # when the operator expected the pickup
        self.planned_dropoff_s = np.full(n, np.nan)
        self.assigned_busy = np.zeros(n, bool)  # assigned to a taxi still serving a customer
        # the columns read per request in the run, out of pandas once
        self.ids: list[str] = requests.request_id.tolist()
        self.request_time_s = requests.request_time_s.to_numpy(float)
        self.origin = requests.origin.to_numpy(np.int64)
        self.destination = requests.destination.to_numpy(np.int64)
        self.origin_pos_m = requests.origin_pos_m.to_numpy(float)
        self.destination_pos_m = requests.destination_pos_m.to_numpy(float)
        self.row_of = {r: i for i, r in enumerate(self.ids)}
        self.dest: dict[str, tuple[int, float]] = {}  # person (requests and placeholders)
        self.next_row = 0

    def pid(self, i: int) -> str:
        return self.ids[i]

    def release(self, until_s: float, sumo: SumoTaxis, served: np.ndarray, meso: bool) -> list[int]:
        """Persons in SUMO for the requests up to ``until_s``; rows returned. Requests the
        operator cannot route (and in meso, rides within one edge) never enter SUMO."""
        added, t = [], self.request_time_s
        while self.next_row < len(t) and t[self.next_row] < until_s:
            i = self.next_row
            self.next_row += 1
            o, d = int(self.origin[i]), int(self.destination[i])
            # meso cannot drop off a ride that stays within one segment
            if not (served[o] and served[d]) or (meso and o == d):
                self.status[i] = RequestState.UNROUTABLE
                continue
            pid = self.ids[i]
            arrival = float(self.destination_pos_m[i])
            if not sumo.add_rider(pid, o, float(self.origin_pos_m[i]), t[i], d, arrival):
                self.status[i] = RequestState.UNROUTABLE
                continue
            self.dest[pid] = (d, arrival)
            added.append(i)
        return added

    def assign(
        self, i: int, vehicle: str, now: float, pickup_s: float, dropoff_s: float, busy: bool
    ) -> None:
        """Request ``i`` goes to ``vehicle`` at ``now``, to be picked up at ``pickup_s`` and
        dropped off at ``dropoff_s``; ``busy``: the taxi has a customer to serve first."""
        self.status[i] = RequestState.ASSIGNED
        self.vehicle[i] = vehicle
        self.assigned_s[i], self.assigned_busy[i] = now, busy
        self.planned_pickup_s[i], self.planned_dropoff_s[i] = pickup_s, dropoff_s

    def unassign(self, i: int, state: RequestState) -> None:
        self.status[i] = state
        self.vehicle[i] = ""
        self.assigned_s[i] = self.planned_pickup_s[i] = self.planned_dropoff_s[i] = np.nan
        self.assigned_busy[i] = False


class FleetState:
    """Each taxi's open persons (``queue``), the request it is assigned while busy
    (``deferred``), and when and where it will be free."""

    def __init__(self, ids: list[str], edge: np.ndarray, pos: np.ndarray, now: float):
        self.ids = ids
        self.row = {v: i for i, v in enumerate(ids)}
        self.queue: list[list[str]] = [[] for _ in ids]
        # sent to SUMO once the taxi is idle: dispatching a taxi that has customers duplicates
        # its driven route in SUMO, which makes every later dispatch of that taxi slower
        self.deferred: dict[int, str] = {}
        self.free_s = np.full(len(ids), float(now))
        self.free_edge = edge.copy()
        self.free_pos = pos.copy()
        self.gone = np.zeros(len(ids), bool)  # left the network

    def drop(self, v: int, pid: str) -> None:
        """Take ``pid`` off taxi ``v``'s plan."""
        self.queue[v] = [p for p in self.queue[v] if p != pid]

    def idle(self, now: float) -> np.ndarray:
        """Taxis with nothing planned, free by ``now`` and in the network."""
        return np.array(
            [
                i
                for i, q in enumerate(self.queue)
                if not q and self.free_s[i] <= now and not self.gone[i]
            ],
            dtype=np.int64,
        )
