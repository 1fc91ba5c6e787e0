"""How late against plan the operator's pickups come in SUMO, and the margin it plans with."""

from __future__ import annotations

from collections import deque

import numpy as np

#: Recent pickups the margin is learnt from, and the fewest it is learnt from.
PICKUPS_KEPT, PICKUPS_NEEDED = 200, 20


class PickupLateness:
    """The lateness (actual minus planned pickup time, s) of the recent pickups.

    A pickup still to come counts with the lateness it has reached, and one cancelled late with
    the lateness it had then. The margin is the ``quantile`` of these (0: none), and
    ``first_margin_s`` until there are :data:`PICKUPS_NEEDED` of them.
    """

    def __init__(self, quantile: float, first_margin_s: float):
        self.quantile, self.first_margin_s = quantile, first_margin_s
        self.planned_s: dict[str, float] = {}  # person dispatched to -> planned pickup
        self._seen_s: deque[float] = deque(maxlen=PICKUPS_KEPT)

    def expect(self, pid: str, planned_s: float) -> None:
        """A taxi was sent to pick up ``pid`` at ``planned_s``."""
        self.planned_s[pid] = float(planned_s)

    def record(self, pid: str, now: float) -> None:
        """``pid`` was picked up, or cancelled late, at ``now``."""
        if pid in self.planned_s:
            self._seen_s.append(now - self.planned_s.pop(pid))

    def due(self, by_s: float) -> list[str]:
        """The persons whose pickup was planned by ``by_s``."""
        return [p for p, t in self.planned_s.items() if t <= by_s]

    def forget(self, pid: str) -> None:
        self.planned_s.pop(pid, None)

    def margin_s(self, now: float) -> float:
        """Seconds ahead of its deadline a pickup is planned."""
        if self.quantile == 0:
            return 0.0
        overdue = [now - t for t in self.planned_s.values() if t < now]
        if len(self._seen_s) + len(overdue) < PICKUPS_NEEDED:
            return self.first_margin_s
        lateness = np.concatenate([np.fromiter(self._seen_s, float), overdue])
        return max(float(np.quantile(lateness, self.quantile)), 0.0)
