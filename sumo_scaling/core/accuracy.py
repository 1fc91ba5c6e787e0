"""Trip-time error statistics: the paper's table of absolute errors."""

from __future__ import annotations

import numpy as np

PERCENTILES = (5, 25, 50, 75, 95)


def error_stats(predicted_s: np.ndarray, recorded_s: np.ndarray, exact_s: float = 1.0) -> dict:
    """Absolute trip-time error percentiles, maximum and share within ``exact_s`` (seconds)."""
    err = np.abs(np.asarray(predicted_s, float) - np.asarray(recorded_s, float))
    err = err[np.isfinite(err)]
    if len(err) == 0:
        return {
            **{f"p{p}_s": None for p in PERCENTILES},
            "max_s": None,
            "exact_share": None,
            "n": 0,
        }
    q = np.percentile(err, PERCENTILES)
    out = {f"p{p}_s": round(float(v), 3) for p, v in zip(PERCENTILES, q)}
    out["max_s"] = round(float(err.max()), 3)
    out["exact_share"] = round(float(np.mean(err <= exact_s)), 5)
    out["n"] = int(len(err))
    return out
