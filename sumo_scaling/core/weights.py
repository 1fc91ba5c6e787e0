"""SUMO edgeData weight files (``--weight-files`` of sumo and duarouter): written from travel
times per period, read back onto a network as :class:`TravelTimes`."""

from __future__ import annotations

import gzip
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from .errors import InputError, require_file
from .files import open_text_output, write_atomic
from .network import Network


def write_weight_file(
    path: str | Path,
    interval_id: str,
    edge_id: np.ndarray,
    begin_s: np.ndarray,
    period_s: float,
    traveltime_s: np.ndarray,
) -> Path:
    """One ``<interval>`` per period with the travel time of every edge (``--weight-files``).

    ``traveltime_s`` has shape (periods, edges); begins are seconds from midnight of the
    simulated day. A path ending in ``.gz`` is written gzip-compressed (with no name or time in
    its header, so that the same times give the same bytes); sumo and duarouter read either.
    """
    quoted = [quoteattr(str(e)) for e in edge_id]

    def write(tmp: Path) -> None:
        with open_text_output(tmp, Path(path).name.endswith(".gz")) as fh:
            fh.write('<?xml version="1.0" encoding="UTF-8"?>\n')
            fh.write(
                "<!-- travel times by sumo-scaling, for the weight-files option -->\n<meandata>\n"
            )
            for b, row in zip(begin_s, traveltime_s):
                fh.write(
                    f'    <interval id={quoteattr(interval_id)} begin="{b:.2f}" '
                    f'end="{b + period_s:.2f}">\n'
                )
                fh.write(
                    "".join(
                        f'        <edge id={q} traveltime="{v:.3f}"/>\n'
                        for q, v in zip(quoted, row)
                    )
                )
                fh.write("    </interval>\n")
            fh.write("</meandata>\n")

    return write_atomic(path, write)


def weight_file_name(method: str) -> str:
    """The name of a method's weight file in a calibration's output directory."""
    return f"weights_{method}.xml.gz"


def read_weight_file(path: str | Path) -> tuple[np.ndarray, np.ndarray, list[dict[str, float]]]:
    """Intervals of an edgeData file: begins, ends and per interval edge id -> traveltime."""
    path = require_file(path, "weight file")
    opener = gzip.open if path.name.endswith(".gz") else open
    try:
        with opener(path, "rb") as fh:
            intervals = list(_intervals(fh))
    except (ET.ParseError, TypeError, ValueError, OSError, EOFError) as exc:
        raise InputError(f"{path} is not a readable edgeData weight file: {exc}") from None
    if not intervals:
        raise InputError(f"{path} holds no <interval>")
    begins, ends, times = zip(*intervals)
    return np.array(begins), np.array(ends), list(times)


def _intervals(fh):
    """(begin, end, edge id -> traveltime) of each ``<interval>`` of an edgeData stream."""
    for _, el in ET.iterparse(fh, events=("end",)):
        if el.tag == "interval":
            times = {
                e.get("id"): float(e.get("traveltime"))
                for e in el.iter("edge")
                if e.get("traveltime") is not None
            }
            yield float(el.get("begin")), float(el.get("end")), times
            el.clear()


def traveltime_matrix(
    path: str | Path, network: Network
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A weight file's intervals on a network: begins, ends and (intervals x edges) seconds.

    Edges the file does not list keep their free-flow time; a file that lists edges the network
    does not have (one of another network) is refused.
    """
    begins, ends, times = read_weight_file(path)
    tt = np.tile(network.free_flow_time_s, (len(begins), 1))
    index = {e: i for i, e in enumerate(network.edge_id)}
    listed = set().union(*(set(i) for i in times))
    unknown = sorted(e for e in listed - set(index) if not e.startswith(":"))
    if unknown:
        raise InputError(
            f"{path}: {len(unknown)} of its {len(listed)} edges are not in the network "
            f"{network.path} (such as {unknown[0]!r}): a weight file of another network?"
        )
    for row, interval in zip(tt, times):
        known = [(index[e], v) for e, v in interval.items() if e in index]
        if known:
            idx, val = np.array(known).T
            row[idx.astype(np.int64)] = val
    if not np.all(np.isfinite(tt)) or np.any(tt <= 0):
        raise InputError(f"{path}: travel times must be positive numbers")
    return begins, ends, tt


@dataclass(frozen=True)
class TravelTimes:
    """Edge travel times per interval (``traveltime_s``: intervals x edges); outside every
    interval, free flow."""

    name: str
    begin_s: np.ndarray
    end_s: np.ndarray
    traveltime_s: np.ndarray

    @classmethod
    def free_flow(cls, network: Network) -> TravelTimes:
        return cls("free", np.zeros(0), np.zeros(0), np.zeros((0, network.n_edges)))

    @classmethod
    def from_weight_file(
        cls, path: str | Path, network: Network, name: str | None = None
    ) -> TravelTimes:
        begins, ends, tt = traveltime_matrix(path, network)
        stem = Path(path).name.removesuffix(".gz").removesuffix(".xml")
        return cls(name or stem.removeprefix("weights_"), begins, ends, tt)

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

    def most(self, begin: float, end: float, network: Network) -> np.ndarray:
        """Every edge's greatest travel time in ``[begin, end]``."""
        times = [begin, *self.changes(begin, end), end]
        return np.max([self.at(t, network) for t in times], axis=0)
