"""The optimal return of the swing-up, and how close a controller comes to it on the same starts.

    python -m experiments.return_bound --out runs/return_bound [--compare runs/eval_plan/results.json ...]

Solves the task by dynamic programming on the true state (``compact_jax.envs.optimal``), under the default dynamics
(MuJoCo's Euler, dm_control's) and under the other integrator (RK4, what the first agents were trained on), and reports

- the optimal expected return under each: the optimal value from rest, averaged over the start angle (uniform in
  [−π, π), as the environment draws it), and the optimal return by start angle;
- the optimal controller run in the MJX environment from the ``--episodes`` starts of ``--seed``, which are the starts
  ``experiments.evaluate`` uses at that seed, with the grid's prediction beside it (default dynamics);
- how often even the optimal controller's mean over ``--window`` random episodes reaches ``--target`` (the paper's
  858.6, a mean over a handful of episodes), by Monte Carlo over start angles;
- for every ``--compare`` file (``results.json`` of ``experiments.evaluate``): the optimal controller on the same
  starts under the dynamics that evaluation ran (its ``integrator``; files without one predate the choice and ran
  RK4), the gap per episode and the fraction of the optimum the controller reaches.

Writes ``OUT/results.json`` and ``OUT/optimal_return_by_start.png`` (optimal return vs start angle, with the compared
controllers' episodes on it) and prints a table.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from compact_jax.envs import PendulumConfig, PendulumSwingup
from compact_jax.envs.optimal import OptimalConfig, OptimalSwingup
from compact_jax.envs.pendulum import INTEGRATORS
from compact_jax.envs.rollout import episode, feedback
from compact_jax.io import atomic_savefig, atomic_write_json
from compact_jax.paper import TARGET_RETURN
from compact_jax.presets import from_preset, preset_names
from experiments import cli

# experiments.evaluate records the integrator its episodes ran; results written before it did ran RK4.
LEGACY_INTEGRATOR = "rk4"

def optimal_episodes(env: PendulumSwingup, solver: OptimalSwingup, seed: int, episodes: int):
    """The optimal controller from the starts ``experiments.evaluate`` uses at ``seed``: (start angles, returns)."""
    keys = jax.random.split(jax.random.PRNGKey(seed), episodes)

    def run(values, keys):  # the values table as an argument, not a constant (OptimalSwingup.action)
        act = feedback(lambda state: solver(state, values))
        return jax.vmap(lambda k: episode(env, act, None, k)[0])(keys)

    returns = jax.jit(run)(solver.values, keys)
    starts = jax.jit(jax.vmap(lambda k: env.reset(jax.random.split(k)[0]).info["angle"]))(keys)  # eager: ~1 min
    return np.asarray(starts), np.asarray(returns)


def window_mean_reaches(solver: OptimalSwingup, target: float, window: int, samples: int, seed: int) -> float:
    """P(mean optimal return over ``window`` uniform random starts >= target), Monte Carlo."""
    rng = np.random.default_rng(seed)
    angles = jnp.asarray(rng.uniform(-np.pi, np.pi, (samples, window)), jnp.float32)
    values = solver.value(angles, jnp.zeros_like(angles), solver.horizon)
    return float(jnp.mean(jnp.mean(values, axis=1) >= target))


def read_evaluation(path: str) -> dict:
    """A ``results.json`` of ``experiments.evaluate``, checked for what the comparison needs; files written before
    ``returns`` was the name of the episode returns (``rewards``) are read too."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"--compare {path}: no such file")
    try:
        result = json.loads(p.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"--compare {path} is not valid JSON ({e})") from None
    if not isinstance(result, dict):
        raise ValueError(f"--compare {path} is not a results.json of experiments.evaluate")
    if "returns" not in result and "rewards" in result:
        result = {**result, "returns": result["rewards"]}
    missing = [k for k in ("seed", "episodes", "returns") if k not in result]
    if missing:
        raise ValueError(f"--compare {path} lacks {missing}: pass a results.json of experiments.evaluate")
    def is_int(x):
        return isinstance(x, int) and not isinstance(x, bool)

    wrong = [k for k, ok in (("seed", is_int(result["seed"])),
                             ("episodes", is_int(result["episodes"])),
                             ("returns", isinstance(result["returns"], list) and all(
                                 isinstance(r, (int, float)) and not isinstance(r, bool) and math.isfinite(r)
                                 for r in result["returns"])),
                             ("integrator", isinstance(result.get("integrator", LEGACY_INTEGRATOR), str))) if not ok]
    if wrong:
        raise ValueError(f"--compare {path}: {wrong} have the wrong type (seed and episodes integers, returns a list "
                         "of finite numbers, integrator a string)")
    if not 0 <= result["seed"] <= cli.SEED_MAX:  # (experiments.evaluate's --seed range: what a PRNG key takes)
        raise ValueError(f"--compare {path}: seed {result['seed']} is outside [0, {cli.SEED_MAX}], the seeds "
                         "experiments.evaluate runs")
    if not 1 <= result["episodes"] <= cli.EPISODES_MAX:
        raise ValueError(f"--compare {path}: episodes {result['episodes']} is outside [1, {cli.EPISODES_MAX}]")
    if len(result["returns"]) != result["episodes"]:
        raise ValueError(f"--compare {path} has {len(result['returns'])} returns for {result['episodes']} episodes")
    result.setdefault("integrator", LEGACY_INTEGRATOR)
    if result["integrator"] not in INTEGRATORS:
        raise ValueError(f"--compare {path} has integrator {result['integrator']!r}, not one of {list(INTEGRATORS)}")
    return result


def plot_by_start(path: Path, solvers: dict[str, OptimalSwingup], default: str, realised: dict,
                  comparisons: list[dict], target: float):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(10, 6.5))
    for integrator, solver in solvers.items():
        order = np.argsort(np.asarray(solver.angles))
        ax.plot(np.degrees(np.asarray(solver.angles))[order], np.asarray(solver.start_values())[order], color="k",
                lw=1.5 if integrator == default else 0.8, ls="-" if integrator == default else ":",
                label=f"optimal (dynamic programming), {integrator}, mean {solver.expected_return():.1f}")
    ax.scatter(realised["start_angle_deg"], realised["returns"], s=30, facecolors="none", edgecolors="k",
               label=f"optimal controller run in MJX ({default})")
    for comparison, colour in zip(comparisons, plt.rcParams["axes.prop_cycle"].by_key()["color"]):
        ax.scatter(comparison["start_angle_deg"], comparison["returns"], s=18, color=colour,
                   label=f"{comparison['label']} ({comparison['integrator']}): {comparison['return_mean']:.1f} "
                         f"({100 * comparison['fraction_of_optimal']:.1f} % of optimal on its starts)")
    ax.axhline(target, color="tab:red", ls="--", lw=1, label=f"target {target}")
    ax.set(xlabel="start angle (deg, 0 = upright, at rest)", ylabel="episode return", xlim=(-180, 180),
           title="Swing-up: the best return any controller can get, by start")
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=2)
    fig.tight_layout()
    atomic_savefig(fig, path)
    plt.close(fig)


def build_parser() -> argparse.ArgumentParser:
    p = cli.parser("python -m experiments.return_bound", __doc__)
    cli.add_out(p, "results.json and the figure")
    cli.add_seed(p, 1000, "starts of the MJX check (those of experiments.evaluate --seed) and the Monte Carlo seed")
    cli.add_positive(p, "--episodes", 30, f"episodes of the optimal controller in MJX, in [1, {cli.EPISODES_MAX}] "
                                          "(default 30)", maximum=cli.EPISODES_MAX)
    p.add_argument("--compare", nargs="*", default=[],
                   help="results.json files of experiments.evaluate to compare with the optimum on their starts "
                        f"(their seed in [0, {cli.SEED_MAX}], episodes in [1, {cli.EPISODES_MAX}], checked first)")
    p.add_argument("--grid", choices=preset_names(OptimalConfig), default="default",
                   help="dynamic-programming grid: default (720 angles × 481 velocities × 9 torques) or coarse")
    p.add_argument("--target", type=cli.finite_float, default=TARGET_RETURN,
                   help="return to compare with (default: the paper's)")
    cli.add_positive(p, "--window", 10, "episodes a reported mean is taken over (default 10)")
    cli.add_positive(p, "--samples", 100_000, "Monte Carlo draws of --window starts (>= 100)", minimum=100)
    cli.add_no_progress(p)
    return p


def run(args) -> dict:
    evaluations = [(path, read_evaluation(path)) for path in args.compare]
    out = cli.out_dir(args)
    default = PendulumConfig.default().integrator
    # The default dynamics first, then the other(s): each evaluation is compared under the dynamics it ran.
    integrators = [default] + [name for name in INTEGRATORS if name != default]
    envs = {name: PendulumSwingup(PendulumConfig(integrator=name)) for name in integrators}
    runs = {(default, args.seed, args.episodes)} | {(e["integrator"], e["seed"], e["episodes"]) for _, e in evaluations}
    with tqdm(total=len(integrators) + len(runs), desc="return bound", unit="stage", disable=args.no_progress) as bar:
        solvers = {}
        for name in integrators:
            solvers[name] = OptimalSwingup(envs[name], from_preset(OptimalConfig, args.grid))
            solvers[name].values.block_until_ready()  # so the bar times the solve, not its dispatch
            bar.update()
        rollouts = {}
        for integrator, seed, episodes in sorted(runs):
            rollouts[integrator, seed, episodes] = optimal_episodes(envs[integrator], solvers[integrator], seed,
                                                                    episodes)
            bar.update()

    solver = solvers[default]
    starts, returns = rollouts[default, args.seed, args.episodes]
    realised = {
        "integrator": default, "seed": args.seed, "episodes": args.episodes,
        "start_angle_deg": np.degrees(starts).round(2).tolist(), "returns": returns.tolist(),
        "return_mean": float(returns.mean()), "return_std": float(returns.std()),
        "predicted_mean": float(jnp.mean(solver.value(jnp.asarray(starts), 0.0, solver.horizon))),
        # the old names, kept for one release
        "rewards": returns.tolist(), "mean_reward": float(returns.mean()), "std_reward": float(returns.std()),
    }
    comparisons = []
    for path, evaluation in evaluations:
        starts, best = rollouts[evaluation["integrator"], evaluation["seed"], evaluation["episodes"]]
        theirs = np.asarray(evaluation["returns"], float)
        comparisons.append({
            "file": cli.display_path(path), "label": Path(path).parent.name,
            "controller": evaluation.get("controller"), "checkpoint": evaluation.get("checkpoint"),
            "integrator": evaluation["integrator"], "seed": evaluation["seed"], "episodes": evaluation["episodes"],
            "start_angle_deg": np.degrees(starts).round(2).tolist(), "returns": theirs.tolist(),
            "optimal_returns": best.tolist(), "return_mean": float(theirs.mean()),
            "optimal_mean_same_starts": float(best.mean()), "gap": float(best.mean() - theirs.mean()),
            "fraction_of_optimal": float(theirs.mean() / best.mean()),
            "mean_reward": float(theirs.mean()),  # the old name, kept for one release
        })
    angles_5deg = np.arange(-180, 180, 5.0)

    def summary(s: OptimalSwingup) -> dict:
        return {
            "expected_optimal_return": s.expected_return(),
            "optimal_return_std_over_starts": float(np.asarray(s.start_values()).std()),
            "bottom_start_optimal_return": float(s.value(jnp.pi, 0.0, s.horizon)),
            "optimal_by_start": {
                "angle_deg": angles_5deg.tolist(),
                "return": np.asarray(s.value(jnp.radians(angles_5deg), 0.0, s.horizon)).round(1).tolist(),
            },
            "dynamics": dataclasses.asdict(s.dynamics),
        }

    by_integrator = {name: summary(s) for name, s in solvers.items()}
    result = {
        "target_return": args.target, "window": args.window, "integrator": default,
        **{k: v for k, v in by_integrator[default].items() if k != "dynamics"},
        "p_window_mean_reaches_target": window_mean_reaches(solver, args.target, args.window, args.samples,
                                                            args.seed),
        "realised": realised, "comparisons": comparisons,
        "grid": {"name": args.grid, **dataclasses.asdict(solver.config)},
        "dynamics": by_integrator[default]["dynamics"],
        "by_integrator": by_integrator,
    }
    atomic_write_json(out / "results.json", result)
    plot_by_start(out / "optimal_return_by_start.png", solvers, default, realised, comparisons, args.target)

    for name, r in by_integrator.items():
        print(f"optimal expected return ({name}{', default' if name == default else ''}) "
              f"{r['expected_optimal_return']:.1f} (std over starts {r['optimal_return_std_over_starts']:.1f}, "
              f"from the bottom {r['bottom_start_optimal_return']:.1f})")
    print(f"target {args.target}: the optimal controller's mean over {args.window} random episodes reaches it with "
          f"probability {result['p_window_mean_reaches_target']:.2f} ({default})")
    print(f"{'controller':<36} {'dynamics':>8} {'seed':>6} {'episodes':>8} {'mean':>8} {'optimal':>8} {'gap':>7} "
          f"{'of opt.':>8}")
    print(f"{'optimal (DP) in MJX':<36} {default:>8} {args.seed:>6} {args.episodes:>8} {realised['return_mean']:>8.1f} "
          f"{realised['predicted_mean']:>8.1f} {'':>7} {'':>8}")
    for c in comparisons:
        print(f"{c['label'][:36]:<36} {c['integrator']:>8} {c['seed']:>6} {c['episodes']:>8} "
              f"{c['return_mean']:>8.1f} {c['optimal_mean_same_starts']:>8.1f} {c['gap']:>7.1f} "
              f"{100 * c['fraction_of_optimal']:>7.1f}%")
    print(f"wrote {out / 'results.json'}")
    return result


main = cli.command(build_parser, run)


if __name__ == "__main__":
    main()
