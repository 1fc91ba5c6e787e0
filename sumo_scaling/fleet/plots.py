"""PNG figure of a fleet sweep (the paper's Fig. 5)."""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from ..core.figures import figure, save_png


def plot_fleet_sweep(table: pd.DataFrame, path: Path) -> Path:
    """Served share, profit and mean waiting time against fleet size, one line per network."""
    fig, axes = figure(1, 3, figsize=(13, 3.8))
    panels = (
        ("served_share", "served requests [-]"),
        ("profit_usd", "profit [$]"),
        ("wait_mean_s", "mean waiting time [s]"),
    )
    for ax, (col, label) in zip(axes, panels):
        for name, rows in table.groupby("network", sort=False):
            rows = rows.sort_values("fleet")
            ax.plot(rows.fleet, rows[col], marker="o", label=name)
        ax.set_xlabel("fleet size [vehicles]")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(title="network")
    fig.tight_layout()
    return save_png(fig, path)
