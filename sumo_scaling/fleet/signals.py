"""Signal programs SUMO drives with in micro.

The calibrated edge times already hold the city's signal delay: they come from trips that waited
at its real signals. SUMO's fixed-time programs (90 s cycles, uncoordinated) add a second,
random wait on top. ``actuated`` programs keep every signal's phases and their order but end a
green once no vehicle comes (after :data:`MIN_GREEN_S`), so a vehicle meets a short red rather
than a long one; what SUMO still adds is then part of the tuned edge delays (:mod:`.tuning`).
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from xml.sax.saxutils import quoteattr

from sumolib import xml as sumoxml

from ..core.errors import InputError
from ..core.files import write_text_atomic
from ..core.network import Network

SIGNALS = ("actuated", "fixed")
PROGRAM_ID = "sumo-scaling"
MIN_GREEN_S = 5.0


def validate_signals(signals: str) -> str:
    if signals not in SIGNALS:
        raise InputError(f"unknown signals {signals!r}: use one of {', '.join(SIGNALS)}")
    return signals


@lru_cache(maxsize=4)
def actuated_programs(net_file: str) -> str:
    """An additional file with every signal's program of ``net_file`` as a vehicle-actuated one
    (SUMO's ``actuated`` type): the same phases, each green lasting from :data:`MIN_GREEN_S` up
    to its fixed duration while vehicles keep coming. Loaded after the network, it replaces the
    fixed-time program."""
    lines, seen = ['<?xml version="1.0" encoding="UTF-8"?>\n', "<additional>\n"], set()
    for logic in sumoxml.parse(net_file, "tlLogic"):
        if logic.id in seen:
            continue
        seen.add(logic.id)
        lines.append(
            f'    <tlLogic id={quoteattr(logic.id)} type="actuated" '
            f'programID="{PROGRAM_ID}" offset="0">\n'
        )
        for phase in logic.phase:
            duration, state = float(phase.duration), phase.state
            green = ("G" in state or "g" in state) and "y" not in state
            span = (
                f' minDur="{min(MIN_GREEN_S, duration):g}" maxDur="{duration:g}"' if green else ""
            )
            lines.append(f'        <phase duration="{duration:g}" state="{state}"{span}/>\n')
        lines.append("    </tlLogic>\n")
    lines.append("</additional>\n")
    return "".join(lines)


def write_signals(path: str | Path, network: Network, signals: str) -> Path | None:
    """The signal programs of ``signals`` as an additional file (None for ``fixed``: the
    network's own)."""
    if validate_signals(signals) == "fixed":
        return None
    return write_text_atomic(path, actuated_programs(str(network.path)))
