"""Latency summaries shared by the benchmarks."""

from __future__ import annotations

import numpy as np


def percentiles(times_s, scale: float, qs: tuple[int, ...] = (50, 90)) -> dict[str, float]:
    """``{"p<q>": ..., "mean": ..., "n": ...}`` of the times ``times_s`` (seconds) multiplied by ``scale``."""
    t = np.asarray(times_s) * scale
    return {**{f"p{q}": float(np.percentile(t, q)) for q in qs}, "mean": float(t.mean()), "n": int(t.size)}
