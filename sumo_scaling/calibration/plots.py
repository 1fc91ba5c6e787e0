"""PNG figures of a calibration: error ranges (paper Fig. 3), distances (Fig. 2), maps (Fig. 4)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..core.figures import figure, save_png
from .registry import REGISTRY

if TYPE_CHECKING:
    from .pipeline import Calibration

#: Upper bounds (seconds) of the absolute-error ranges of the error-range histogram.
ERROR_RANGES_S = (1, 60, 120, 300, 600, np.inf)
ERROR_LABELS = ("≤1 s", "1 s–1 min", "1–2 min", "2–5 min", "5–10 min", ">10 min")


def error_shares(error_s: np.ndarray) -> np.ndarray:
    """Share of trips in each of :data:`ERROR_RANGES_S`."""
    err = np.abs(error_s[np.isfinite(error_s)])
    edges = np.concatenate([[-np.inf], ERROR_RANGES_S])
    counts = np.histogram(err, bins=edges)[0]
    return counts / max(len(err), 1)


def plot_error_ranges(cal: Calibration, path: Path) -> Path:
    """Grouped bars: share of trips per absolute-error range, per method, in sample and held out."""
    dur = cal.trips.duration_s.to_numpy()
    kinds = ["in_sample"] + (["held_out"] if cal.config.folds else [])
    fig, axes = figure(1, len(kinds), figsize=(6.5 * len(kinds), 4.2), squeeze=False)
    methods = list(cal.config.methods)
    width = 0.8 / len(methods)
    for ax, kind in zip(axes[0], kinds):
        for i, m in enumerate(methods):
            shares = error_shares(cal.trips[f"{m}_{kind}_s"].to_numpy() - dur)
            ax.bar(
                np.arange(len(ERROR_LABELS)) + (i - (len(methods) - 1) / 2) * width,
                100 * shares,
                width,
                label=REGISTRY[m].label,
                color=REGISTRY[m].colour,
            )
        ax.set_xticks(np.arange(len(ERROR_LABELS)), ERROR_LABELS, rotation=20)
        ax.set_ylabel("trips [%]")
        ax.set_title(f"absolute trip-time error, {kind.replace('_', '-')}")
        ax.legend()
        ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    return save_png(fig, path)


def plot_distances(cal: Calibration, path: Path) -> Path:
    """Recorded against network route distance of every used trip; the axes end at the 99.5th
    percentile and the title counts the trips beyond."""
    rec = cal.trips.distance_m.to_numpy() / 1000
    net = cal.trips.network_distance_m.to_numpy() / 1000
    fig, ax = figure(figsize=(5.5, 5))
    hb = ax.hexbin(rec, net, gridsize=60, bins="log", mincnt=1, cmap="viridis")
    top = float(np.percentile(np.concatenate([rec, net]), 99.5)) if len(rec) else 1.0
    ax.plot([0, top], [0, top], color="red", lw=1, label="equal")
    ax.set_xlim(0, top)
    ax.set_ylim(0, top)
    ax.set_xlabel("recorded distance [km]")
    ax.set_ylabel("network route distance [km]")
    off = np.abs(net - rec)
    beyond = int(((rec > top) | (net > top)).sum())
    ax.set_title(
        f"within 250 m: {np.mean(off <= 0.25):.1%}, within 1 km: {np.mean(off <= 1):.1%}\n"
        f"{len(rec)} trips, {beyond} beyond {top:.1f} km not shown",
        fontsize=10,
    )
    fig.colorbar(hb, ax=ax, label="trips")
    ax.legend(loc="upper left")
    fig.tight_layout()
    return save_png(fig, path)


def plot_period_map(cal: Calibration, method: str, period: int, path: Path) -> Path:
    """Four maps of one period: free-flow speed, observed edges, factors and scaled speed."""
    from matplotlib.collections import LineCollection
    from matplotlib.colors import ListedColormap
    from matplotlib.lines import Line2D

    net = cal.network
    segs = [net.shape_xy[a:b] for a, b in zip(net.shape_start[:-1], net.shape_start[1:])]
    free_kmh = net.speed_mps * 3.6
    x = cal.factors[method][period]
    obs = cal.observed[period]
    two = ListedColormap(["#c8c8c8", "#d62728"])
    panels = [
        ("free-flow speed [km/h]", free_kmh, "viridis", None),
        ("observed edges", obs.astype(float), two, (0, 1)),
        (f"{REGISTRY[method].label} factor", x, "magma_r", (1, float(np.percentile(x, 98)))),
        (f"{REGISTRY[method].label} speed [km/h]", free_kmh / x, "viridis", None),
    ]
    fig, axes = figure(1, 4, figsize=(16, 7.5))
    for ax, (title, values, cmap, lim) in zip(axes, panels):
        lc = LineCollection(segs, array=values, cmap=cmap, linewidths=0.8)
        if lim is not None:
            lc.set_clim(*lim)
        ax.add_collection(lc)
        ax.autoscale()
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(title)
        if cmap is two:
            handles = [Line2D([], [], color=c, lw=2) for c in two.colors[::-1]]
            labels = [f"used by a route ({int(obs.sum())})", f"filled ({int((~obs).sum())})"]
            ax.legend(handles, labels, loc="lower right", fontsize=8)
        else:
            fig.colorbar(lc, ax=ax, shrink=0.6)
    h, m = divmod(int(cal.begin_s[period]) // 60, 60)
    fig.suptitle(f"{REGISTRY[method].label}, period beginning {h:02d}:{m:02d}")
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    return save_png(fig, path)


def plot_overview(cal: Calibration, out: Path) -> dict[str, Path]:
    """The figures of the whole calibration: error ranges and route distances."""
    return {
        "plot_errors": plot_error_ranges(cal, out / "error_ranges.png"),
        "plot_distances": plot_distances(cal, out / "distances.png"),
    }


def plot_busiest_map(cal: Calibration, method: str, out: Path) -> dict[str, Path]:
    """``method``'s map of the period with the most trips."""
    busiest = int(np.bincount(cal.trips.period.to_numpy()).argmax())
    return {f"plot_map_{method}": plot_period_map(cal, method, busiest, out / f"map_{method}.png")}
