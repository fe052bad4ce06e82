"""Figures shared by the experiments (matplotlib, Agg backend, written atomically)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from compact_jax.io import atomic_savefig


def plot_v_traces(path: Path, traces: dict[str, dict], colours: dict[str, str], title: str) -> None:
    """COM-PACT Fig. 2's form: per controller, mean V(t) with its min–max band over episodes, and |angle| below.

    ``traces``: ``{name: {"v": (K, T+1), "angle": (K, T+1) rad}}``.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_v, ax_a) = plt.subplots(2, 1, figsize=(8, 7), sharex=True)
    for name, trace in traces.items():
        v, angle = np.asarray(trace["v"]), np.degrees(np.abs(np.asarray(trace["angle"])))
        steps = np.arange(v.shape[1])
        colour = colours[name]
        ax_v.plot(steps, v.mean(0), color=colour, lw=2.5, label=f"{name} (mean)")
        ax_v.fill_between(steps, v.min(0), v.max(0), color=colour, alpha=0.25, label=f"{name} (min–max)")
        ax_a.plot(steps, angle.mean(0), color=colour, lw=2.0, label=name)
        ax_a.fill_between(steps, angle.min(0), angle.max(0), color=colour, alpha=0.2)
    ax_v.set(ylabel="V(z)", title=title)
    ax_v.legend()
    ax_a.axhline(8.0, color="k", ls="--", lw=0.8, label="8° (reward zone)")
    ax_a.set(xlabel="agent step", ylabel="|angle| (deg)", ylim=(0, 185))
    ax_a.legend()
    fig.tight_layout()
    atomic_savefig(fig, path)
    plt.close(fig)
