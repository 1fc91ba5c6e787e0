"""Trip-time error statistics: the paper's table of absolute errors."""

from __future__ import annotations

import numpy as np

PERCENTILES = (5, 25, 50, 75, 95)


def error_stats(predicted_s: np.ndarray, recorded_s: np.ndarray, exact_s: float = 1.0) -> dict:
    """Absolute trip-time error percentiles, maximum, share within ``exact_s`` (seconds) and the
    root mean squared logarithmic error (RMSLE, of seconds + 1), over the trips with both times."""
    predicted, recorded = np.asarray(predicted_s, float), np.asarray(recorded_s, float)
    ok = np.isfinite(predicted) & np.isfinite(recorded)
    predicted, recorded = predicted[ok], recorded[ok]
    err = np.abs(predicted - recorded)
    if len(err) == 0:
        return {
            **{f"p{p}_s": None for p in PERCENTILES},
            "max_s": None,
            "exact_share": None,
            "rmsle": None,
            "n": 0,
        }
    q = np.percentile(err, PERCENTILES)
    out = {f"p{p}_s": round(float(v), 3) for p, v in zip(PERCENTILES, q)}
    out["max_s"] = round(float(err.max()), 3)
    out["exact_share"] = round(float(np.mean(err <= exact_s)), 5)
    gap = np.log1p(np.maximum(predicted, 0.0)) - np.log1p(np.maximum(recorded, 0.0))
    out["rmsle"] = round(float(np.sqrt(np.mean(gap**2))), 5)
    out["n"] = int(len(err))
    return out
