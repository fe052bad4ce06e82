"""Robustness before hardware: the verdict of a pruned controller and of the dense one under model mismatch.

    python -m experiments.robustness --model runs/stability_boundary/pruned_model --out runs/robustness \\
        [--controller policy|plan] [--episodes 20] [--seed 0]

A controller that is stable in the simulator it was verified in may not be on the hardware: the pole is heavier or
longer than modelled, the hinge's friction differs, the command reaches the motor a step late, the camera is noisy.
Both the pruned controller (``--model``: a ``pruned_model/`` of a coefficient search) and the dense agent it was cut
from run the same fresh verdict episodes (``compact_jax.lyapunov.verdict``: task, hold, pushes in place, the large
kick) in each mismatched loop:

- ``nominal`` (the env the agent was trained in);
- ``mass x0.8 … x1.2``, ``length x0.8 … x1.2``: the bob's mass and the pole's length (the frames show the longer or
  shorter pole), ±10 and ±20 %;
- ``damping x0.5``, ``damping x2``: the hinge's damping;
- ``delay 1``: every action reaches the motor one agent step (0.16 s) late;
- ``pixels 10`` / ``pixels 25``: Gaussian noise of that std (0–255 units) on every frame the controller sees.

Each loop is judged with the criteria calibrated on the *nominal* dense loop (V's and the physical part's): a rate
that falls under mismatch is the controller's, the gap between pruned and dense what the pruning cost. Every rate
comes with its count and Clopper–Pearson 95 % interval. Writes ``results.json`` (``conditions``: per condition the
dense and pruned ``physical`` / ``lyapunov`` / ``both`` rates and returns; ``pruned_model``, ``dense``, ``episodes``,
``seed``) and ``robustness.png``; prints a table.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from compact_jax.envs.pendulum import PendulumSwingup
from compact_jax.io import atomic_savefig, atomic_write_json
from compact_jax.lyapunov.calibration import verdict_traces
from compact_jax.lyapunov.closed_loop import ActionPerturbation
from compact_jax.lyapunov.io import load_criteria, load_lyapunov, load_physical_criteria, lyapunov_path
from compact_jax.lyapunov.verdict import VerdictConfig, episode_verdict, summary
from compact_jax.presets import from_preset, preset_names
from compact_jax.pruning import expand
from compact_jax.search.select import finite_params
from compact_jax.streams import episode_keys
from compact_jax.tdmpc.checkpoint import agent_env, load_agent
from compact_jax.tdmpc.controller import CONTROLLERS
from experiments import cli
from experiments.finetune import load_model

STREAM = "robustness"


def conditions(nominal) -> list[tuple[str, object, ActionPerturbation]]:
    """``(name, env config, perturbation)`` of every mismatched loop (the module docstring's list)."""
    out = [("nominal", nominal, ActionPerturbation.none())]
    for f in (0.8, 0.9, 1.1, 1.2):
        out.append((f"mass x{f:g}", dataclasses.replace(nominal, bob_mass=nominal.bob_mass * f),
                    ActionPerturbation.none()))
    for f in (0.8, 0.9, 1.1, 1.2):
        out.append((f"length x{f:g}", dataclasses.replace(nominal, pole_length=nominal.pole_length * f),
                    ActionPerturbation.none()))
    for f in (0.5, 2.0):
        out.append((f"damping x{f:g}", dataclasses.replace(nominal, damping=nominal.damping * f),
                    ActionPerturbation.none()))
    out.append(("delay 1", nominal, ActionPerturbation.delayed(1)))
    for std in (10.0, 25.0):
        out.append((f"pixels {std:g}", nominal, ActionPerturbation.noisy_pixels(std)))
    return out


def build_parser():
    p = cli.parser("python -m experiments.robustness", __doc__)
    cli.add_out(p, "results.json and robustness.png")
    cli.add_seed(p, help="seed of the episode starts (the robustness stream)")
    p.add_argument("--model", default=None, help="the pruned agent (a pruned_model/ folder; required)")
    p.add_argument("--teacher", default=None,
                   help="the dense agent (default: the one the model records it was cut from)")
    p.add_argument("--lyapunov", default=None, help="V and its criteria (default: <dense agent>/lyapunov)")
    p.add_argument("--controller", choices=CONTROLLERS, default="policy",
                   help="policy (default) or plan (the MPPI planner; a GPU run)")
    cli.add_positive(p, "--episodes", 20, "fresh verdict episodes per condition and controller (default 20)",
                     maximum=100_000)
    p.add_argument("--verdict", choices=preset_names(VerdictConfig), default="default",
                   help="the verdict episodes' phases (VerdictConfig preset; default: default, tiny: for tests)")
    p.add_argument("--conditions", nargs="+", default=None, metavar="NAME",
                   help="only these conditions (default: all; e.g. nominal 'delay 1')")
    cli.add_no_progress(p)
    return p


def _plot(path: Path, rows: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5), sharey=True)
    x = np.arange(len(rows))
    for ax, part in zip(axes, ("physical", "lyapunov")):
        for dx, who, colour in ((-0.18, "dense", "tab:blue"), (0.18, "pruned", "tab:orange")):
            r = [row[who][part] for row in rows]
            rate = np.asarray([v["rate"] for v in r])
            lo, hi = np.asarray([v["interval"][0] for v in r]), np.asarray([v["interval"][1] for v in r])
            ax.errorbar(x + dx, rate, yerr=[rate - lo, hi - rate], fmt="o", capsize=3, color=colour, label=who)
        ax.set_xticks(x, [row["condition"] for row in rows], rotation=60, ha="right")
        ax.set(title=f"{part} part (95 % CI)", ylim=(-0.05, 1.05), ylabel="pass rate")
        ax.legend()
    fig.tight_layout()
    atomic_savefig(fig, path)
    plt.close(fig)


def run(args) -> dict:
    model, small_cfg, small, plan, dense_path = load_model(args, "test")
    cfg, params = load_agent(dense_path)
    lyap_cfg, v_variables, meta = load_lyapunov(args.lyapunov or lyapunov_path(dense_path), ref_params=params)
    criteria, physical = load_criteria(meta), load_physical_criteria(meta, args.controller)
    verdict = from_preset(VerdictConfig, args.verdict)
    nominal = agent_env(dense_path).config
    todo = conditions(nominal)
    if args.conditions is not None:
        names = [c[0] for c in todo]
        unknown = [n for n in args.conditions if n not in names]
        if unknown:
            raise ValueError(f"--conditions {unknown}: not a condition; choose from {names}")
        todo = [c for c in todo if c[0] in args.conditions]
    c = np.asarray(plan.coefficients, np.float32)
    pruned = expand(plan.groups, small, c)
    if jax.tree.structure(pruned) != jax.tree.structure(params):
        raise ValueError(f"the pruned model {cli.display_path(model)} was not cut from {cli.display_path(dense_path)}")
    out = cli.out_dir(args)
    t0 = time.perf_counter()
    keys = episode_keys(args.seed, STREAM, args.episodes)
    population = jax.tree.map(lambda d, p: jnp.stack([d, jnp.asarray(p)]), params, pruned)
    ok = finite_params(population)
    rows = []
    with tqdm(total=len(todo) * 2 * args.episodes, desc="robustness", unit="episode", disable=args.no_progress) as bar:
        for name, env_config, perturbation in todo:
            env = PendulumSwingup(env_config)
            both = jax.tree.map(lambda x: jnp.stack([x, x]), perturbation)
            tr = verdict_traces(params, v_variables, keys, env=env, cfg=cfg, lyap_cfg=lyap_cfg,
                                controller=args.controller, verdict=verdict, population=population, perturbation=both,
                                progress=lambda k: bar.update(2 * k))
            row = {"condition": name}
            for i, who in enumerate(("dense", "pruned")):
                pe = episode_verdict({k: x[i] for k, x in tr.items()}, criteria, physical, verdict,
                                     env.episode_length, bool(ok[i]))
                s = summary(pe)
                row[who] = {"physical": s["physical"], "lyapunov": s["lyapunov"], "both": s["gate"],
                            "v_rejects_physical": s["v_rejects_physical"], "return_mean": s["return_mean"],
                            "failed_tests": s["failed_tests"]}
            rows.append(row)
    result = {"experiment": "robustness", "seed": args.seed, "controller": args.controller,
              "pruned_model": cli.display_path(model), "dense": cli.display_path(dense_path),
              "episodes": args.episodes, "seed_stream": STREAM, "verdict": verdict.to_dict(),
              "criteria": criteria.to_dict(), "physical_criteria": physical.to_dict(), "conditions": rows,
              "wall_s": round(time.perf_counter() - t0, 1)}
    atomic_write_json(out / "results.json", result)
    _plot(out / "robustness.png", rows)
    print(f"{'condition':<15} {'dense physical':>15} {'pruned physical':>16} {'dense V':>8} {'pruned V':>9} "
          f"{'dense ret':>9} {'pruned ret':>10}")
    for r in rows:
        d, p = r["dense"], r["pruned"]
        print(f"{r['condition']:<15} {d['physical']['k']:>9}/{d['physical']['n']:<5} {p['physical']['k']:>10}/"
              f"{p['physical']['n']:<5} {d['lyapunov']['k']:>8} {p['lyapunov']['k']:>9} {d['return_mean']:>9.1f} "
              f"{p['return_mean']:>10.1f}")
    print(f"wrote {cli.display_path(out / 'results.json')} and {cli.display_path(out / 'robustness.png')}")
    return result


main = cli.command(build_parser, run)


if __name__ == "__main__":
    main()
