"""PNG figures, headless (matplotlib's Agg backend) and byte-reproducible."""

from __future__ import annotations

from pathlib import Path

from .files import write_atomic


def figure(*args, **kw):
    """``plt.subplots`` on the Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt.subplots(*args, **kw)


def save_png(fig, path: Path) -> Path:
    """Write ``fig`` atomically, without the metadata that would change between runs."""
    import matplotlib.pyplot as plt

    def write(tmp: Path) -> None:
        fig.savefig(tmp, format="png", dpi=110, metadata={"Software": None})

    write_atomic(path, write)
    plt.close(fig)
    return path
