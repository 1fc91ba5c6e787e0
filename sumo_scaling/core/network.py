"""Build a SUMO network from OSM with netconvert and load it as per-edge arrays.

The loaded :class:`Network` holds every normal (non-internal) edge of the ``.net.xml`` with its
length, free-flow speed, shape and vehicle-class permission, plus the edge-to-edge connections that
a passenger car may use, each with the length of the junction lanes it crosses.
"""

from __future__ import annotations

import gzip
import hashlib
import shutil
import subprocess
import xml.etree.ElementTree as ET
import zipfile
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
import pyproj
import scipy.sparse as sp

from .errors import InputError, require_file
from .files import write_atomic, write_text_atomic
from .progress import status

VCLASS = "passenger"


def sumo_binary(name: str) -> str:
    """Path of a SUMO executable (netconvert, sumo, duarouter, ...) of the eclipse-sumo wheel."""
    try:
        import sumo

        candidate = Path(sumo.SUMO_HOME) / "bin" / name
        if candidate.is_file():
            return str(candidate)
    except ImportError:
        pass
    found = shutil.which(name)
    if found is None:
        raise InputError(f"SUMO executable '{name}' not found: install eclipse-sumo")
    return found


def _default_typemap() -> Path:
    """SUMO's own OSM edge types (lanes, permissions, priorities and default speeds)."""
    import sumo

    path = Path(sumo.SUMO_HOME) / "data" / "typemap" / "osmNetconvert.typ.xml"
    return require_file(path, "SUMO's OSM typemap (install eclipse-sumo)")


def _sumo_version() -> str:
    out = subprocess.run([sumo_binary("netconvert"), "--version"], capture_output=True, text=True)
    return out.stdout.splitlines()[0] if out.stdout else ""


def build_network(
    osm_file: str | Path,
    *,
    net_file: str | Path | None = None,
    config_file: str | Path | None = None,
    force: bool = False,
    progress: bool = False,
    speeds_file: str | Path | None = None,
) -> Path:
    """Import an OSM file with netconvert, reusing the result while its inputs are unchanged.

    Parameters
    ----------
    osm_file
        OpenStreetMap XML (``.osm`` or ``.osm.gz``).
    net_file
        Output ``.net.xml.gz``; default: beside the OSM file.
    config_file
        netconvert configuration (``.netccfg``) with the import options; default:
        ``netconvert.netccfg`` beside the OSM file if present, else the built-in city options.
    force
        Rebuild even if the cached network matches.
    progress
        Say on stderr when netconvert runs (it takes seconds to minutes).
    speeds_file
        SUMO edge type file whose ``speed`` of each OSM highway type applies where a way has no
        ``maxspeed`` tag, over SUMO's own typemap (whose defaults are those of roads outside
        German towns); default: ``speeds.typ.xml`` beside the OSM file if present.

    Returns
    -------
    Path of the network file.
    """
    osm_file = require_file(osm_file, "OSM file")
    if config_file is None:
        local = osm_file.parent / "netconvert.netccfg"
        config_file = local if local.is_file() else Path(__file__).parent / "netconvert.netccfg"
    config_file = require_file(config_file, "netconvert configuration")
    if speeds_file is None and (osm_file.parent / "speeds.typ.xml").is_file():
        speeds_file = osm_file.parent / "speeds.typ.xml"
    if speeds_file is not None:
        speeds_file = require_file(speeds_file, "speeds file")
    if net_file is None:
        stem = osm_file.name.removesuffix(".gz").removesuffix(".osm")
        net_file = osm_file.parent / f"{stem}.net.xml.gz"
    net_file = Path(net_file)
    key_file = net_file.with_name(net_file.name + ".key")
    digest = hashlib.sha256()
    parts = [osm_file.read_bytes(), config_file.read_bytes(), _sumo_version().encode()]
    if speeds_file is not None:  # SUMO's own typemap goes with its version
        parts.append(speeds_file.read_bytes())
    for part in parts:
        digest.update(hashlib.sha256(part).digest())
    key = digest.hexdigest()
    if not force and net_file.is_file() and key_file.is_file() and key_file.read_text() == key:
        return net_file
    status(progress, f"netconvert: importing {osm_file.name} into {net_file.name} ...")
    cmd = [sumo_binary("netconvert"), "-c", str(config_file), "--osm-files", str(osm_file)]
    if speeds_file is not None:
        cmd += ["--type-files", f"{_default_typemap()},{speeds_file}"]

    def convert(tmp: Path) -> None:
        proc = subprocess.run(
            [*cmd, "-o", str(tmp), "--no-warnings"], capture_output=True, text=True
        )
        if proc.returncode != 0:
            last = (proc.stderr.strip().splitlines() or ["(no message)"])[-1]
            raise InputError(f"netconvert failed on {osm_file}: {last}")

    # netconvert compresses by the name's ending; concurrent imports each write their own file
    write_atomic(
        net_file, convert, suffix=".net.xml.gz" if net_file.suffix == ".gz" else ".net.xml"
    )
    write_text_atomic(key_file, key)
    return net_file


def _allows(lane: ET.Element, vclass: str = VCLASS) -> bool:
    allow = lane.get("allow")
    if allow is not None:
        tokens = allow.split()
        return vclass in tokens or "all" in tokens
    disallow = lane.get("disallow", "").split()
    return vclass not in disallow and "all" not in disallow


def _parse_shape(text: str) -> np.ndarray:
    return np.array([[float(v) for v in p.split(",")[:2]] for p in text.split()], dtype=float)


@dataclass(frozen=True, eq=False)
class Network:
    """A SUMO network as arrays over its normal edges (index ``i`` is ``edge_id[i]``).

    Attributes
    ----------
    edge_id, edge_type
        String arrays.
    length_m, speed_mps
        Edge length and speed limit of its first lane (SUMO's free-flow speed).
    n_lanes
        Lanes of each edge (their ids are ``{edge_id}_0`` ...).
    passenger
        Whether a passenger car may use the edge.
    shape_start, shape_xy
        Edge ``i``'s polyline is ``shape_xy[shape_start[i]:shape_start[i+1]]`` in network metres.
    arc_from, arc_to, arc_via_length_m, arc_via_time_s
        Connections usable by passenger cars: from edge, to edge, length of the junction lanes
        crossed and their time at the lanes' speed limits.
    n_other_edges
        Edges that are neither normal nor internal (crossings, walking areas, connectors).
    """

    path: Path
    edge_id: np.ndarray
    edge_type: np.ndarray
    length_m: np.ndarray
    speed_mps: np.ndarray
    n_lanes: np.ndarray
    passenger: np.ndarray
    shape_start: np.ndarray
    shape_xy: np.ndarray
    arc_from: np.ndarray
    arc_to: np.ndarray
    arc_via_length_m: np.ndarray
    arc_via_time_s: np.ndarray
    proj_parameter: str
    net_offset: tuple[float, float]
    conv_boundary: tuple[float, float, float, float]
    n_other_edges: int = 0
    _index: dict[str, int] = field(repr=False, default_factory=dict)

    @property
    def n_edges(self) -> int:
        return len(self.edge_id)

    @property
    def free_flow_time_s(self) -> np.ndarray:
        return self.length_m / self.speed_mps

    def index(self, edge_ids) -> np.ndarray:
        """Positions of the given edge ids (KeyError for an unknown one)."""
        if not self._index:
            self._index.update({e: i for i, e in enumerate(self.edge_id)})
        return np.array([self._index[e] for e in edge_ids], dtype=np.int64)

    def edge_graph(self, weight: np.ndarray, reverse: bool = False) -> sp.csr_matrix:
        """The edge graph (edges as nodes, connections as arcs) with one ``weight`` per arc;
        ``reverse``: every arc turned around (searches toward a destination)."""
        ends = (self.arc_to, self.arc_from) if reverse else (self.arc_from, self.arc_to)
        return sp.csr_matrix((weight, ends), shape=(self.n_edges, self.n_edges))

    def time_graph(self, traveltime_s: np.ndarray) -> sp.csr_matrix:
        """The edge graph by time: an arc costs its junction lanes' time plus its next edge's."""
        return self.edge_graph(traveltime_s[self.arc_to] + self.arc_via_time_s)

    @cached_property
    def main_component(self) -> np.ndarray:
        """Edges of the edge graph's largest strongly connected part: each reaches every other."""
        from scipy.sparse.csgraph import connected_components

        graph = self.edge_graph(np.ones(len(self.arc_from)))
        _, label = connected_components(graph, directed=True, connection="strong")
        return label == np.bincount(label).argmax()

    @cached_property
    def transformer(self) -> pyproj.Transformer:
        return pyproj.Transformer.from_proj(
            pyproj.Proj("EPSG:4326"), pyproj.Proj(self.proj_parameter), always_xy=True
        )

    def lonlat_to_xy(self, lon: np.ndarray, lat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """WGS84 longitude/latitude to network x/y in metres."""
        x, y = self.transformer.transform(np.asarray(lon, float), np.asarray(lat, float))
        return np.asarray(x) + self.net_offset[0], np.asarray(y) + self.net_offset[1]

    def xy_to_lonlat(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        lon, lat = self.transformer.transform(
            np.asarray(x) - self.net_offset[0],
            np.asarray(y) - self.net_offset[1],
            direction="INVERSE",
        )
        return np.asarray(lon), np.asarray(lat)

    def _segments(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Straight segments of all edge shapes: edge index, start, end, length."""
        seg_edge = np.repeat(np.arange(self.n_edges), np.diff(self.shape_start) - 1)
        is_start = np.ones(len(self.shape_xy), bool)
        is_start[self.shape_start[1:] - 1] = False
        a, b = self.shape_xy[is_start], self.shape_xy[np.roll(is_start, 1)]
        return seg_edge, a, b, np.hypot(*(b - a).T)

    @cached_property
    def shape_length_m(self) -> np.ndarray:
        """Length of every edge's shape polyline (SUMO's ``length_m`` may differ from it)."""
        seg_edge, _, _, seg_len = self._segments()
        return np.bincount(seg_edge, seg_len, self.n_edges)

    def shape_pieces(self, max_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Edge shapes cut into straight pieces of at most ``max_m``, in shape order.

        Returns ``(edge_index, start_xy, end_xy, offset_m)``; ``offset_m`` is the distance along the
        edge's shape polyline from its first point to the piece's start.
        """
        n_pts = np.diff(self.shape_start)
        seg_edge, a, b, seg_len = self._segments()
        cum = np.cumsum(seg_len)
        first_seg = np.concatenate([[0], np.cumsum(n_pts - 1)[:-1]])
        edge_cum0 = np.where(n_pts > 1, cum[first_seg] - seg_len[first_seg], 0.0)
        seg_off = cum - seg_len - np.repeat(edge_cum0, n_pts - 1)
        pieces = np.maximum(1, np.ceil(seg_len / max_m)).astype(np.int64)
        seg_of = np.repeat(np.arange(len(a)), pieces)
        k = np.arange(len(seg_of)) - np.repeat(np.cumsum(pieces) - pieces, pieces)
        f0 = k / pieces[seg_of]
        f1 = (k + 1) / pieces[seg_of]
        d = b - a
        return (
            seg_edge[seg_of],
            a[seg_of] + d[seg_of] * f0[:, None],
            a[seg_of] + d[seg_of] * f1[:, None],
            seg_off[seg_of] + seg_len[seg_of] * f0,
        )

    def densified(self, step_m: float) -> tuple[np.ndarray, np.ndarray]:
        """Points along every edge shape at most ``step_m`` apart, vertices included.

        Returns ``(edge_index, xy)``.
        """
        edge_idx, starts, _, _ = self.shape_pieces(step_m)
        ends = self.shape_xy[self.shape_start[1:] - 1]
        return (np.concatenate([edge_idx, np.arange(self.n_edges)]), np.concatenate([starts, ends]))

    def edge_cells(self, cell_m: float) -> tuple[sp.csr_matrix, np.ndarray]:
        """Grid cells of side ``cell_m`` (network metres) each edge's shape passes through.

        Returns a binary CSR matrix (edges x cells) and the cells' (column, row) grid indices.
        """
        edge_idx, pts = self.densified(cell_m / 8.0)
        ij = np.floor(pts / cell_m).astype(np.int64)
        cells, cell_of_pt = np.unique(ij, axis=0, return_inverse=True)
        m = sp.csr_matrix(
            (np.ones(len(edge_idx)), (edge_idx, cell_of_pt.ravel())),
            shape=(self.n_edges, len(cells)),
        )
        m.data[:] = 1.0
        return m, cells

    @cached_property
    def centroid_xy(self) -> np.ndarray:
        """Mean shape point of every edge."""
        edge_idx, pts = self.densified(50.0)
        counts = np.bincount(edge_idx, minlength=self.n_edges)
        return np.column_stack(
            [np.bincount(edge_idx, pts[:, k], self.n_edges) / counts for k in range(2)]
        )


#: The version of what :func:`load_network` reads from a network file: caches of another
#: version are read afresh.
ARRAYS_VERSION = 1
_ARRAYS = (
    "edge_id edge_type length_m speed_mps n_lanes passenger shape_start shape_xy arc_from arc_to"
    " arc_via_length_m arc_via_time_s"
).split()


def load_network(net_file: str | Path) -> Network:
    """Read a SUMO ``.net.xml`` (or ``.net.xml.gz``) into a :class:`Network`.

    The arrays are kept beside the file (``<net file>.arrays.npz``, where it can be written) and
    read from there while the file's bytes stay the same.

    Raises
    ------
    InputError
        If the file is missing, not a SUMO network, has no geo-projection or no drivable edge.
    """
    net_file = require_file(net_file, "network file")
    key = f"{ARRAYS_VERSION}:{hashlib.sha256(net_file.read_bytes()).hexdigest()}"
    cache = net_file.with_name(net_file.name + ".arrays.npz")
    net = _cached_network(net_file, cache, key)
    if net is None:
        net = _parse_network(net_file)
        try:
            write_atomic(cache, lambda tmp: _save_arrays(net, key, tmp))
        except OSError:
            pass  # a read-only place: parsed each time
    return net


def _save_arrays(net: Network, key: str, path: Path) -> None:
    arrays = {name: getattr(net, name) for name in _ARRAYS}
    for name in ("edge_id", "edge_type"):
        arrays[name] = np.array(list(arrays[name]), dtype=str)
    with open(path, "wb") as fh:
        np.savez(
            fh,
            key=np.array(key),
            proj_parameter=np.array(net.proj_parameter),
            net_offset=np.array(net.net_offset),
            conv_boundary=np.array(net.conv_boundary),
            n_other_edges=np.array(net.n_other_edges),
            **arrays,
        )


def _cached_network(net_file: Path, cache: Path, key: str) -> Network | None:
    """The network kept in ``cache`` if it was made from a file of this ``key``."""
    try:
        with np.load(cache, allow_pickle=False) as npz:
            if str(npz["key"]) != key:
                return None
            arrays = {name: npz[name] for name in _ARRAYS}
            rest = {name: npz[name] for name in ("net_offset", "conv_boundary")}
            proj, n_other = str(npz["proj_parameter"]), int(npz["n_other_edges"])
    except (OSError, ValueError, KeyError, zipfile.BadZipFile):
        return None
    for name in ("edge_id", "edge_type"):
        arrays[name] = arrays[name].astype(object)
    return Network(
        path=net_file,
        proj_parameter=proj,
        net_offset=tuple(float(v) for v in rest["net_offset"]),
        conv_boundary=tuple(float(v) for v in rest["conv_boundary"]),
        n_other_edges=n_other,
        **arrays,
    )


def _parse_network(net_file: Path) -> Network:
    """:func:`load_network` from the file itself."""
    opener = gzip.open if net_file.name.endswith(".gz") else open
    ids, types, lengths, speeds, allowed, shapes, lane_counts = [], [], [], [], [], [], []
    lane_ok: dict[tuple[str, int], bool] = {}
    internal_len: dict[str, float] = {}
    internal_time: dict[str, float] = {}
    raw_conns: list[tuple[str, str, int, int, str]] = []
    internal_next: dict[str, str] = {}
    location: dict[str, str] = {}
    n_other = 0
    try:
        with opener(net_file, "rb") as fh:
            for _, el in ET.iterparse(fh, events=("end",)):
                tag = el.tag
                if tag == "edge":
                    eid = el.get("id")
                    lanes = el.findall("lane")
                    if el.get("function") == "internal":
                        # SUMO's router charges an internal edge its first lane's length
                        length = float(lanes[0].get("length"))
                        for ln in lanes:
                            internal_len[ln.get("id")] = length
                            internal_time[ln.get("id")] = length / float(lanes[0].get("speed"))
                    elif el.get("function") in (None, "normal") and lanes:
                        ids.append(eid)
                        types.append(el.get("type", ""))
                        lengths.append(float(lanes[0].get("length")))
                        speeds.append(float(lanes[0].get("speed")))
                        lane_counts.append(len(lanes))
                        oks = [_allows(ln) for ln in lanes]
                        for ln, ok in zip(lanes, oks):
                            lane_ok[(eid, int(ln.get("index")))] = ok
                        allowed.append(any(oks))
                        shape = el.get("shape") or lanes[len(lanes) // 2].get("shape")
                        shapes.append(_parse_shape(shape))
                    else:
                        n_other += 1
                    el.clear()
                elif tag == "connection":
                    frm, to = el.get("from"), el.get("to")
                    if frm.startswith(":"):
                        via = el.get("via")
                        lane = f"{frm}_{el.get('fromLane')}"
                        if via:
                            internal_next[lane] = via
                    else:
                        raw_conns.append(
                            (
                                frm,
                                to,
                                int(el.get("fromLane")),
                                int(el.get("toLane")),
                                el.get("via", ""),
                            )
                        )
                    el.clear()
                elif tag == "location":
                    location = dict(el.attrib)
    except ET.ParseError as exc:
        raise InputError(f"{net_file} is not a readable SUMO network: {exc}") from None
    if not location or not ids:
        raise InputError(f"{net_file} is not a SUMO network (no <location> or no edges)")
    proj = location.get("projParameter", "!")
    if proj == "!":
        raise InputError(
            f"{net_file} has no geo-projection (projParameter '!'): build it from OSM "
            "or with netconvert --proj.utm so that trip coordinates can be placed"
        )
    index = {e: i for i, e in enumerate(ids)}
    arcs: dict[tuple[int, int], tuple[float, float]] = {}
    for frm, to, fl, tl, via in raw_conns:
        if frm not in index or to not in index:
            continue
        if not (lane_ok.get((frm, fl), False) and lane_ok.get((to, tl), False)):
            continue
        via_len, via_s, lane, hops = 0.0, 0.0, via, 0
        while lane and hops < 8:
            via_len += internal_len.get(lane, 0.0)
            via_s += internal_time.get(lane, 0.0)
            lane, hops = internal_next.get(lane, ""), hops + 1
        key = (index[frm], index[to])
        best = arcs.get(key, (np.inf, np.inf))
        arcs[key] = (min(via_len, best[0]), min(via_s, best[1]))
    keys = sorted(arcs)
    arc_arr = np.array(keys, dtype=np.int64).reshape(-1, 2)
    offsets = np.cumsum([0] + [len(s) for s in shapes])
    offset = tuple(float(v) for v in location.get("netOffset", "0,0").split(","))
    boundary = tuple(float(v) for v in location.get("convBoundary", "0,0,0,0").split(","))
    speed = np.array(speeds)
    if np.any(speed <= 0):
        raise InputError(f"{net_file}: edge {ids[int(np.argmin(speed))]} has no positive speed")
    return Network(
        path=net_file,
        edge_id=np.array(ids, dtype=object),
        edge_type=np.array(types, dtype=object),
        length_m=np.array(lengths),
        speed_mps=speed,
        n_lanes=np.array(lane_counts, np.int64),
        passenger=np.array(allowed, bool),
        shape_start=offsets.astype(np.int64),
        shape_xy=np.concatenate(shapes),
        arc_from=arc_arr[:, 0],
        arc_to=arc_arr[:, 1],
        arc_via_length_m=np.array([arcs[k][0] for k in keys]),
        arc_via_time_s=np.array([arcs[k][1] for k in keys]),
        proj_parameter=proj,
        net_offset=(offset[0], offset[1]),
        conv_boundary=(boundary[0], boundary[1], boundary[2], boundary[3]),
        n_other_edges=n_other,
        _index=index,
    )
