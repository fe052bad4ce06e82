"""Component sensitivity (COM-PACT, Fig. 4): prune one component at a time and watch the closed loop.

    python -m experiments.component_sensitivity --out runs/component_sensitivity [--controller policy|plan]

For each component the controller reads — the encoder and pi for ``--controller policy``; also dynamics, reward and
the Q heads (q1 and q2 together) for ``plan`` — every one of its component-specific groups is pruned with the same
coefficient (the fraction of units removed), every other group is left dense, at each ``--coefficients`` value.
Each controller runs ``--episodes`` fresh starts (the verification stream), with and without compensation
(``--compensations``, by default ``none`` and ``lstsq``, the units ordered by ``--importance`` either way), next to
the dense agent: mean return, the fraction of the dense-certified episodes on which V stays stable, and the fraction
of the episodes on which the dense pole settles upright where the pruned one settles too (the physical check, on
the same starts).

Writes ``results.json`` (one row per component, compensation and coefficient: the TOLD and component sparsity,
return, V-stable and settled fractions) and ``component_sensitivity.png`` (return and V-stable fraction against the
coefficient, one colour per component, solid with compensation, dashed without).
"""

from __future__ import annotations

import time

import jax
import numpy as np

from compact_jax.io import atomic_savefig, atomic_write_json
from compact_jax.pruning import COMPENSATIONS, prepare, sparsity
from compact_jax.pruning.compensation import DEFAULT_RIDGE
from compact_jax.search.evaluate import evaluate_population, population
from compact_jax.tdmpc.controller import CONTROLLERS, controller_kind
from compact_jax.streams import episode_keys
from compact_jax.search.problem import (Problem, component_params,
                                        load_problem, searched_groups)
from experiments import cli

# the components pruned one at a time: the Q heads count as one (the planner reads min(Q1, Q2))
COMPONENTS = {"encoder": ("encoder",), "pi": ("pi",), "dynamics": ("dynamics",), "reward": ("reward",),
              "q": ("q1", "q2")}
DEFAULT_COEFFICIENTS = "0.1,0.2,0.3,0.4,0.5,0.6,0.7,0.8,0.9"


def _floats(text: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"--coefficients takes comma-separated numbers in (0, 1), got {text!r}") from None
    if not values or not all(0.0 < v < 1.0 for v in values):
        raise ValueError(f"--coefficients takes comma-separated numbers in (0, 1), got {text!r}")
    return values


def build_parser():
    p = cli.parser("python -m experiments.component_sensitivity", __doc__)
    cli.add_out(p, "results.json, component_sensitivity.png")
    cli.add_seed(p, help="seed of the calibration and verification starts")
    cli.add_checkpoint(p, "dense TD-MPC agent (default: the shipped agent)")
    p.add_argument("--lyapunov", default=None, help="its Lyapunov function (default: <checkpoint>/lyapunov)")
    p.add_argument("--controller", choices=CONTROLLERS, default="policy",
                   help="policy (default: encoder and pi) or plan (every component; the MPPI planner, GPU-sized)")
    p.add_argument("--coefficients", default=DEFAULT_COEFFICIENTS,
                   help=f"fractions of each group's units removed (comma-separated; default {DEFAULT_COEFFICIENTS})")
    p.add_argument("--compensations", default="none,lstsq",
                   help=f"compensations compared (comma-separated, of {', '.join(COMPENSATIONS)}; default none,lstsq)")
    p.add_argument("--importance", choices=cli.SEARCH_IMPORTANCE, default="obs",
                   help="unit importance that orders pruning within a group (default obs)")
    p.add_argument("--ridge", type=cli.non_negative_float, default=DEFAULT_RIDGE,
                   help=f"ridge of the lstsq refit (default {DEFAULT_RIDGE})")
    cli.add_positive(p, "--calibration-episodes", 32, "dense closed-loop episodes for calibration (default 32)")
    cli.add_positive(p, "--episodes", 16, "episodes per controller (verification starts; default 16)")
    cli.add_positive(p, "--batch", 24, "controllers evaluated per vmapped call (default 24)")
    return p


def component_coefficients(problem: Problem, component: str, value: float) -> np.ndarray:
    """Coefficient ``value`` on every searched group inside ``component`` (``COMPONENTS``), 0 elsewhere."""
    inside = set(COMPONENTS[component])
    c = np.zeros(len(problem.groups), np.float32)
    for name in searched_groups(problem.groups, problem.setup.controller):
        if set(problem.groups[name].components) <= inside:
            c[problem.groups.index(name)] = value
    return c


def evaluate(problem: Problem, comp, cs: np.ndarray, keys, batch: int) -> dict[str, np.ndarray]:
    """Return, V-stable fraction on the dense-certified episodes and settled fraction where the dense one settles,
    of the controllers pruned with each row of ``cs``; the dense controller's too (``"dense"``)."""
    dense = jax.tree.map(lambda x: x[None], problem.params)
    out = jax.tree.map(np.asarray, evaluate_population(dense, problem.params, problem.v_variables, keys, problem.setup))
    certified = out["per_episode"]["stable"][0].astype(bool)
    settled0 = out["per_episode"]["angle_settled"][0].astype(bool)
    rows = {"return_mean": [], "stable_on_certified": [], "settled_on_dense_settled": []}
    for start in range(0, len(cs), batch):
        part = cs[start: start + batch]
        pop = population(part, problem.params, comp, problem.groups)
        res = jax.tree.map(np.asarray, evaluate_population(pop, problem.params, problem.v_variables, keys,
                                                           problem.setup))
        stable = res["per_episode"]["stable"].astype(bool)
        settled = res["per_episode"]["angle_settled"].astype(bool)
        rows["return_mean"] += res["aggregate"]["return_mean"].tolist()
        rows["stable_on_certified"] += (stable[:, certified].mean(1) if certified.any() else
                                        np.full(len(part), np.nan)).tolist()
        rows["settled_on_dense_settled"] += (settled[:, settled0].mean(1) if settled0.any() else
                                             np.full(len(part), np.nan)).tolist()
    return {"dense": {"return_mean": float(out["aggregate"]["return_mean"][0]),
                      "certified_episodes": int(certified.sum()), "settled_episodes": int(settled0.sum())},
            **{k: np.asarray(v) for k, v in rows.items()}}


def plot(path, rows: list[dict], dense_return: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_r, ax_s) = plt.subplots(1, 2, figsize=(12, 4.5))
    colours = dict(zip(COMPONENTS, ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple")))
    styles = {"none": "--", "mean": ":", "lstsq": "-"}
    for (component, method) in dict.fromkeys((r["component"], r["compensation"]) for r in rows):
        sel = [r for r in rows if r["component"] == component and r["compensation"] == method]
        x = [r["coefficient"] for r in sel]
        kw = dict(color=colours[component], ls=styles[method], marker="o", ms=3, label=f"{component}, {method}")
        ax_r.plot(x, [r["return_mean"] for r in sel], **kw)
        ax_s.plot(x, [r["stable_on_certified"] for r in sel], **kw)
    ax_r.axhline(dense_return, color="k", lw=0.8, label="dense")
    ax_r.axhline(0.95 * dense_return, color="k", lw=0.8, ls=":", label="95 % of dense")
    ax_r.set(xlabel="fraction of the component's units removed", ylabel="mean return", title="return")
    ax_s.set(xlabel="fraction of the component's units removed", ylabel="V-stable on dense-certified episodes",
             title="stability", ylim=(-0.05, 1.05))
    ax_r.legend(fontsize=7)
    fig.tight_layout()
    atomic_savefig(fig, path)
    plt.close(fig)


def run(args) -> dict:
    t0 = time.perf_counter()
    values = _floats(args.coefficients)
    methods = [m.strip() for m in args.compensations.split(",") if m.strip()]
    bad = [m for m in methods if m not in COMPENSATIONS]
    if not methods or bad:
        raise ValueError(f"--compensations: unknown {bad or methods}; choose from {list(COMPENSATIONS)}")
    if not args.ridge >= 0:
        raise ValueError(f"--ridge must be >= 0, got {args.ridge}")
    problem = load_problem(args.checkpoint, args.lyapunov, args.controller, args.importance, 1.0,
                           calibration_episodes=args.calibration_episodes, seed=args.seed,
                           calibrate=any(m != "none" for m in methods))
    out = cli.out_dir(args)
    components = [k for k, comps in COMPONENTS.items()
                  if set(comps) <= set(controller_kind(args.controller).components)]
    cs, index = [], []
    for component in components:
        for v in values:
            cs.append(component_coefficients(problem, component, v))
            index.append((component, v))
    cs = np.stack(cs)
    keys = episode_keys(args.seed, "evaluation", args.episodes)
    rows, dense = [], None
    for method in methods:
        res = evaluate(problem, prepare(problem.groups, problem.calibration, method, args.ridge), cs, keys, args.batch)
        dense = res["dense"]
        for i, (component, v) in enumerate(index):
            comps = COMPONENTS[component]
            total = component_params(problem.groups, comps)
            rows.append({"component": component, "compensation": method, "coefficient": v,
                         "sparsity": float(sparsity(problem.groups, problem.params, cs[i])),
                         "component_sparsity": 1.0 - component_params(problem.groups, comps, cs[i]) / total,
                         "return_mean": float(res["return_mean"][i]),
                         "stable_on_certified": _num(res["stable_on_certified"][i]),
                         "settled_on_dense_settled": _num(res["settled_on_dense_settled"][i])})
    result = {"experiment": "component_sensitivity", "seed": args.seed, "controller": args.controller,
              "checkpoint": cli.display_path(cli.checkpoint_path(args)), "importance": args.importance,
              "episodes": args.episodes, "seed_stream": "evaluation", "dense": dense,
              "calibration": problem.pruning_info, "rows": rows, "wall_s": round(time.perf_counter() - t0, 1)}
    atomic_write_json(out / "results.json", result)
    plot(out / "component_sensitivity.png", rows, dense["return_mean"])
    print(f"dense return {dense['return_mean']:.1f} ({dense['certified_episodes']}/{args.episodes} V-certified)")
    print(f"{'component':<9} {'comp.':<6} " + " ".join(f"{v:>6.2f}" for v in values))
    for component in components:
        for method in methods:
            sel = [r for r in rows if r["component"] == component and r["compensation"] == method]
            print(f"{component:<9} {method:<6} " + " ".join(f"{r['return_mean']:>6.0f}" for r in sel))
    return result


def _num(x) -> float | None:
    return None if not np.isfinite(x) else float(x)


main = cli.command(build_parser, run)


if __name__ == "__main__":
    main()
