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


def plot_search_progress(path: Path, search, objective) -> None:
    """CMA-ES convergence and every controller evaluated (sparsity against stable fraction); ``search``: a
    ``SearchState``, ``objective``: its ``Objective`` (a target band is shaded)."""
    from compact_jax.search.objective import TARGET

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows, ev = search.rows, search.evaluated
    gens = [r.generation for r in rows]
    fig, (ax_f, ax_s) = plt.subplots(1, 2, figsize=(12, 4.5))
    ax_f.plot(gens, [r.fitness_best for r in rows], "o-", ms=3, label="best fitness")
    ax_f.plot(gens, [r.fitness_mean for r in rows], "-", alpha=0.6, label="mean fitness")
    ax_f.set(xlabel="generation", ylabel="fitness (minimised)", title="CMA-ES convergence")
    ax_f.legend()
    s = 100 * np.asarray(ev.sparsity)
    sc = ax_s.scatter(s, ev.stable_fraction, c=ev.generation, s=8, cmap="viridis", alpha=0.7)
    fig.colorbar(sc, ax=ax_s, label="generation")
    if objective.kind == TARGET:
        ax_s.axvspan(100 * objective.target_low, 100 * objective.target_high, color="tab:orange", alpha=0.2,
                     label="target band")
    if search.best_feasible is not None:
        ax_s.axvline(100 * search.best_feasible.sparsity, color="tab:green", ls="--", label="best feasible")
    ax_s.set(xlabel="sparsity (%)", ylabel="stable fraction of the search episodes",
             title="every controller evaluated")
    ax_s.legend(loc="lower left")
    fig.tight_layout()
    atomic_savefig(fig, path)
    plt.close(fig)


def plot_boundary_curve(path: Path, curve: list[dict], points: list[dict], boundary: dict, risk: float) -> None:
    """The segment from the dense loop to the best candidate (COM-PACT's Table 3 along the found direction): each
    part's rate with its 95 % interval against sparsity, on the grid (one stream, the same starts) and at every
    verified point (the sequential tests' episodes), with both parts' boundaries and the confirmed one."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    for rows, marker, label in ((curve, "o-", "grid"), (points, "s", "verified")):
        rows = sorted(rows, key=lambda r: r["sparsity"])
        if not rows:
            continue
        x = np.asarray([100 * r["sparsity"] for r in rows])
        for part, colour in (("physical", "tab:blue"), ("lyapunov", "tab:orange")):
            rate = np.asarray([np.nan if r[part]["rate"] is None else r[part]["rate"] for r in rows])
            lo = np.asarray([r[part]["interval"][0] for r in rows])
            hi = np.asarray([r[part]["interval"][1] for r in rows])
            ax.errorbar(x, rate, yerr=[np.nan_to_num(rate - lo), np.nan_to_num(hi - rate)], fmt=marker,
                        color=colour, capsize=3, alpha=0.9 if label == "grid" else 0.6,
                        label=f"{part} ({label}, 95 % CI)")
    ax.axhline(1 - risk, color="k", ls=":", lw=0.8, label=f"1 - risk = {1 - risk:g}")
    for key, colour in (("physical", "tab:blue"), ("lyapunov", "tab:orange"), ("gate", "tab:green")):
        if boundary.get(key):
            ax.axvline(100 * boundary[key], color=colour, ls="--", lw=0.8,
                       label=f"{'confirmed' if key == 'gate' else key} boundary")
    ax.set(xlabel="sparsity (% of TOLD)", ylabel="rate", ylim=(-0.05, 1.05), title="along the found direction")
    ax.legend(fontsize=7)
    fig.tight_layout()
    atomic_savefig(fig, path)
    plt.close(fig)
