"""Experiment II (COM-PACT, Sec. "Experiments"): the largest sparsity at which the closed loop stays stable.

    python -m experiments.stability_boundary --out runs/stability_boundary [--seed 0] [--preset cpu|gpu]

No sparsity constraint: CMA-ES maximises the sparsity (removed / all 1,548,360 TOLD parameters) of controllers
whose V decreases monotonically to ≈ 0 in every search episode, starting from ``--initial-coefficient`` on every
searched group. After the search, a uniform sweep — the same coefficient on every searched group at each
``--sweep`` sparsity, like the paper's Table 3 — is scored on starts of its own with the search's planner
(``uniform_sweep_with``), so the searched (non-uniform) boundary can be read against the uniform one (a
``--time-budget`` chunk that stops the search runs no sweep; ``experiments.table3`` scores levels with the full
planner).

Outputs as every coefficient search (``experiments.coefficient_search``): ``results.json``, ``search/``
(resumable), ``search_progress.png``, ``lyapunov_dense_vs_pruned.png`` and ``pruned_model/``; plus
``uniform_sweep.png`` and ``boundary_curve.png``. ``results.json`` has ``max_stable_sparsity`` — the sparsity of
the controller confirmed stable with the full verdict at ``--risk`` on fresh starts (``compact_jax.lyapunov.verdict``,
``compact_jax.search.boundary``): the search's best candidate, another one, or the largest ``α`` of the bisection
from the dense loop toward it (0 when nothing pruned passes) — ``boundary`` (the confirmed gate's and each part's),
``confirmation``, ``tests_made``, the ``boundary_curve`` along that direction, ``uniform_sweep`` (per sparsity:
coefficient, stable fraction, violations, return; the search's short check) and ``uniform_max_stable_sparsity``. Exits
with status 1 when the search found no feasible controller or nothing pruned was confirmed.
"""

from __future__ import annotations

import argparse

import numpy as np

from compact_jax.io import atomic_savefig
from compact_jax.lyapunov.metrics import controller_entry
from compact_jax.search.evaluate import evaluate_coefficients
from compact_jax.search.objective import Objective
from compact_jax.streams import episode_keys
from experiments import cli
from compact_jax.search.problem import uniform_coefficients
from experiments.coefficient_search import add_search_args, finish, prepare, run_search, write_outputs


DEFAULT_SWEEP = "0,2,4,6,8,10,12,14"
_fractions = cli.percentages("--sweep")


def build_parser() -> argparse.ArgumentParser:
    p = cli.parser("python -m experiments.stability_boundary", __doc__)
    p.add_argument("--initial-coefficient", type=cli.number(float, above=0, maximum=1), default=None,
                   help="CMA-ES's starting coefficient on every searched group, in (0, --max-coefficient] (0 would "
                        "start on the edge of the search space; default 0.25 with compensation, "
                        "where uniform pruning keeps the dense return up to ≈ 10 %% of TOLD; 0.02 without)")
    p.add_argument("--sweep", type=_fractions, default=_fractions(DEFAULT_SWEEP),
                   help=f"sparsities (%%, comma-separated) of the uniform sweep (default {DEFAULT_SWEEP})")
    cli.add_positive(p, "--sweep-episodes", 20, "task episodes per uniform sweep level, the search's short check "
                                                "(default 20)", maximum=10_000)
    add_search_args(p)
    return p


def uniform_sweep(args, problem) -> list[dict]:
    """Score the uniform coefficient of each sweep sparsity with the search's short check on the ``sweep`` stream's
    starts (one vmapped call)."""
    rows, cs = [], []
    for target in args.sweep:
        try:
            c = uniform_coefficients(problem, target)
        except ValueError as e:
            print(f"sweep: skipping {100 * target:.1f} %: {e}")
            continue
        cs.append(c)
        rows.append({"target": target, "coefficient": float(c.max())})
    if not cs:
        return []
    out = evaluate_coefficients(np.stack(cs), problem.params, problem.v_variables,
                                episode_keys(args.seed, "sweep", args.sweep_episodes), problem.setup,
                                problem.compensation, problem.base)
    for i, row in enumerate(rows):
        m = controller_entry(out["aggregate"], i)
        row.update(sparsity=float(out["sparsity"][i]), stable_fraction=m["stable_fraction"],
                   all_stable=m["all_stable"], violations=m["violations"], return_mean=m["return_mean"],
                   angle_settled_fraction=m["angle_settled_fraction"])
    return rows


def _plot_sweep(path, rows: list[dict], searched: float | None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = [100 * r["sparsity"] for r in rows]
    fig, ax = plt.subplots(figsize=(7, 4.5))
    ax.plot(s, [r["return_mean"] for r in rows], "o-", label="return (uniform)")
    ax.set(xlabel="sparsity (%)", ylabel="mean episode return", title="Uniform pruning sweep vs the searched boundary")
    ax2 = ax.twinx()
    ax2.plot(s, [r["stable_fraction"] for r in rows], "s--", color="tab:red", label="stable fraction (uniform)")
    ax2.set(ylabel="stable fraction", ylim=(-0.05, 1.05))
    if searched is not None:
        ax.axvline(100 * searched, color="tab:green", ls=":", label="searched max stable sparsity")
    fig.legend(loc="lower left")
    fig.tight_layout()
    atomic_savefig(fig, path)
    plt.close(fig)


def run(args) -> dict:
    if args.initial_coefficient is None:
        args.initial_coefficient = 0.02 if args.compensation == "none" else 0.25
    if not 0.0 < args.initial_coefficient <= args.max_coefficient:
        raise ValueError(f"--initial-coefficient must be in (0, --max-coefficient {args.max_coefficient}], "
                         f"got {args.initial_coefficient}")
    inputs = prepare(args)  # bad flags, or --resume without a checkpoint, are refused before any work
    experiment = run_search(args, Objective.max_sparsity(),
                            lambda pb: np.full(pb.space.dim, args.initial_coefficient, np.float32),
                            "stability_boundary", inputs)
    sweep = uniform_sweep(args, inputs.problem)
    result = experiment.result
    stable_sweep = [r["sparsity"] for r in sweep if r["all_stable"]]
    result.update(uniform_sweep=sweep, uniform_sweep_with=result["searched_with"],
                  uniform_max_stable_sparsity=max(stable_sweep) if stable_sweep else None)
    write_outputs(experiment, args)
    _plot_sweep(experiment.out / "uniform_sweep.png", sweep, result["max_stable_sparsity"])
    print(f"{'uniform sparsity':>16} {'stable':>7} {'settled':>8} {'violations':>10} {'return':>7}")
    for r in sweep:
        print(f"{100 * r['sparsity']:>15.2f}% {r['stable_fraction']:>7.2f} {r['angle_settled_fraction']:>8.2f} "
              f"{r['violations']:>10} {r['return_mean']:>7.1f}")
    return finish(result)


main = cli.command(build_parser, run)


if __name__ == "__main__":
    main()
