"""Synthetic ground truth for the tests: a geo-referenced netgenerate grid and trips on it.

Routes of the synthetic trips come from libsumo ``simulation.findRoute`` (shortest distance), not
from the project's router, and their durations from known per-edge factors.
"""

from __future__ import annotations

import json
import re
import subprocess
from pathlib import Path

import numpy as np
import pandas as pd
import pyproj

from sumo_scaling.core.network import Network, load_network, sumo_binary
from sumo_scaling.core.routing import findroute_distance_routes

UTM18 = "+proj=utm +zone=18 +ellps=WGS84 +datum=WGS84 +units=m +no_defs"
ORIGIN_LONLAT = (-73.99, 40.74)
MILE_M = 1609.344


def geo_grid(
    path: Path,
    number: int = 6,
    length_m: float = 200.0,
    speed_mps: float = 13.89,
    jitter_m: float = 25.0,
    seed: int = 0,
    netconvert_options: tuple[str, ...] = (),
) -> Path:
    """A netgenerate grid with jittered junctions (unique shortest paths), placed in Manhattan.

    netgenerate writes no geo-projection; the <location> is replaced by one that puts the grid's
    origin at :data:`ORIGIN_LONLAT` in UTM zone 18. ``netconvert_options`` are added to the
    import (e.g. sidewalks and crossings).
    """
    prefix = path.with_suffix("")
    subprocess.run(
        [
            sumo_binary("netgenerate"),
            "--grid",
            "--grid.number",
            str(number),
            "--grid.length",
            str(length_m),
            "--default.speed",
            str(speed_mps),
            "--no-turnarounds",
            "--plain-output-prefix",
            str(prefix),
            "-o",
            str(prefix) + ".gen.xml",
        ],
        check=True,
        capture_output=True,
    )
    rng = np.random.default_rng(seed)
    nodes = Path(f"{prefix}.nod.xml")
    nodes.write_text(
        re.sub(
            r'x="([-\d.]+)" y="([-\d.]+)"',
            lambda m: (
                f'x="{float(m[1]) + rng.uniform(-jitter_m, jitter_m):.2f}" '
                f'y="{float(m[2]) + rng.uniform(-jitter_m, jitter_m):.2f}"'
            ),
            nodes.read_text(),
        )
    )
    raw = path.with_suffix(".raw.xml")
    subprocess.run(
        [
            sumo_binary("netconvert"),
            "-n",
            str(nodes),
            "-e",
            f"{prefix}.edg.xml",
            "--no-turnarounds",
            *netconvert_options,
            "-o",
            str(raw),
        ],
        check=True,
        capture_output=True,
    )
    text = raw.read_text()
    conv = re.search(r'convBoundary="([^"]+)"', text)[1]
    x0, y0 = pyproj.Proj(UTM18)(*ORIGIN_LONLAT)
    bx = [float(v) for v in conv.split(",")]
    lon1, lat1 = pyproj.Proj(UTM18)(x0 + bx[2], y0 + bx[3], inverse=True)
    location = (
        f'<location netOffset="{-x0:.2f},{-y0:.2f}" convBoundary="{conv}" '
        f'origBoundary="{ORIGIN_LONLAT[0]},{ORIGIN_LONLAT[1]},{lon1:.6f},{lat1:.6f}" '
        f'projParameter="{UTM18}"/>'
    )
    path.write_text(re.sub(r"<location [^>]*/>", location, text, count=1))
    return path


def shortest_routes(net_file: Path, pairs: list[tuple[str, str]]) -> list[tuple[list[str], float]]:
    """(edges, length incl. junctions) of the shortest-distance route of each pair, by libsumo."""
    return findroute_distance_routes(net_file, pairs)


def point_on_edge(
    net: Network, edge: int, pos_m: float, side_m: float = 1.0
) -> tuple[float, float]:
    """Network x/y at ``pos_m`` along an edge, ``side_m`` to the right of its direction."""
    pts = net.shape_xy[net.shape_start[edge] : net.shape_start[edge + 1]]
    seg = np.hypot(*np.diff(pts, axis=0).T)
    s = pos_m * seg.sum() / net.length_m[edge]
    i = min(int(np.searchsorted(np.cumsum(seg), s)), len(seg) - 1)
    f = (s - (np.cumsum(seg)[i] - seg[i])) / seg[i]
    d = (pts[i + 1] - pts[i]) / seg[i]
    p = pts[i] + d * seg[i] * f
    return float(p[0] + d[1] * side_m), float(p[1] - d[0] * side_m)


def make_trips(
    net_file: Path,
    factor: np.ndarray,
    n_trips: int,
    seed: int = 0,
    noise_sd: float = 0.0,
    start: str = "2016-06-09 08:00:00",
    spread_s: float = 1500.0,
    min_edges: int = 2,
) -> tuple[pd.DataFrame, Network]:
    """TLC-style trips between random edge positions with durations from ``factor`` (per edge).

    ``noise_sd`` is the standard deviation of multiplicative log-normal noise on durations.
    """
    net = load_network(net_file)
    rng = np.random.default_rng(seed)
    ids = net.edge_id
    o = rng.integers(0, net.n_edges, n_trips * 2)
    d = rng.integers(0, net.n_edges, n_trips * 2)
    keep = o != d
    o, d = o[keep][:n_trips], d[keep][:n_trips]
    routes = shortest_routes(net_file, [(ids[a], ids[b]) for a, b in zip(o, d)])
    po = rng.uniform(0.2, 0.8, len(o)) * net.length_m[o]
    pd_ = rng.uniform(0.2, 0.8, len(d)) * net.length_m[d]
    free = net.free_flow_time_s
    rows = []
    t0 = pd.Timestamp(start)
    for k, ((edges, length), a, b) in enumerate(zip(routes, o, d)):
        if len(edges) < min_edges:
            continue
        idx = net.index(edges)
        frac = np.ones(len(idx))
        frac[0] = (net.length_m[a] - po[k]) / net.length_m[a]
        frac[-1] = pd_[k] / net.length_m[b]
        duration = float(np.sum(frac * factor[idx] * free[idx]))
        duration *= float(np.exp(rng.normal(0, noise_sd))) if noise_sd else 1.0
        dist = length - po[k] - (net.length_m[b] - pd_[k])
        px, py = point_on_edge(net, a, po[k])
        dx, dy = point_on_edge(net, b, pd_[k])
        (plon, dlon), (plat, dlat) = net.xy_to_lonlat(np.array([px, dx]), np.array([py, dy]))
        pick = t0 + pd.Timedelta(seconds=float(rng.uniform(0, spread_s)))
        rows.append(
            {
                "VendorID": 1,
                "tpep_pickup_datetime": pick.strftime("%Y-%m-%d %H:%M:%S"),
                "tpep_dropoff_datetime": (pick + pd.Timedelta(seconds=round(duration))).strftime(
                    "%Y-%m-%d %H:%M:%S"
                ),
                "passenger_count": 1,
                "trip_distance": round(dist / MILE_M, 4),
                "pickup_longitude": plon,
                "pickup_latitude": plat,
                "dropoff_longitude": dlon,
                "dropoff_latitude": dlat,
                "true_duration_s": duration,
            }
        )
    return pd.DataFrame(rows), net


def quadrant_zones(net: Network, path: Path) -> Path:
    """A GeoJSON zone map of the four quadrants of the network's extent (LocationID 1-4, row by
    row from the south-west), a little larger than the network."""
    x0, y0, x1, y1 = net.conv_boundary
    xm, ym, pad = (x0 + x1) / 2, (y0 + y1) / 2, 300.0
    boxes = [
        (x0 - pad, y0 - pad, xm, ym),
        (xm, y0 - pad, x1 + pad, ym),
        (x0 - pad, ym, xm, y1 + pad),
        (xm, ym, x1 + pad, y1 + pad),
    ]
    features = []
    for k, (a, b, c, d) in enumerate(boxes, start=1):
        lon, lat = net.xy_to_lonlat(np.array([a, c, c, a, a]), np.array([b, b, d, d, b]))
        ring = [[float(u), float(v)] for u, v in zip(lon, lat)]
        features.append(
            {
                "type": "Feature",
                "properties": {"LocationID": k, "zone": f"quadrant {k}"},
                "geometry": {"type": "Polygon", "coordinates": [ring]},
            }
        )
    path.write_text(json.dumps({"type": "FeatureCollection", "features": features}))
    return path
