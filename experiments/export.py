"""Export a (compacted) TD-MPC controller for deployment, and check every export against JAX.

    python -m experiments.export --model runs/stability_boundary/pruned_model --out runs/export_policy
    python -m experiments.export --controller plan --out runs/export_plan           # the shipped agent

``--model`` is any agent checkpoint folder: the shipped agent, a trained one, or a pruned controller (an
experiment's ``pruned_model/``, an agent checkpoint with its pruning plan). The controller's step function
(``compact_jax.tdmpc.controller``: ``policy``, ``obs -> action``; ``plan``, ``(obs, mean, first, key) ->
(action, next_mean, next_first)``, weights closed over) is written as

- ``controller.stablehlo``: ``jax.export`` serialised (``jax.export.deserialize(bytes).call(...)``), and its
  StableHLO text ``controller.mlir`` (the input of ``iree-compile`` for any other target);
- ``controller.onnx``: jax2onnx (opset 26, PRNG spelled out as Threefry), run by onnxruntime;
- ``controller.vmfb``: IREE, llvm-cpu for this host's CPU, run by iree-base-runtime; with ``--cross-compile`` also
  ``controller_<target>.vmfb`` for the aarch64 boards (compiled here, not run: no such board on this machine).

Parity: ``--steps`` observations are recorded from a real episode of the agent's own env (the policy drives, so
recording is cheap even for the planner), the JAX step runs through them (the planner's state chained from step
to step), and every runtime gets the same inputs. ``results.json`` has each format's largest absolute difference
from JAX (per output, and how many steps exceed ``--tolerance``); the run fails (exit 1) if any step does. For the
planner, ``value_parity`` also checks its continuous part alone (Eq. 6's values of random sequences), which says
whether a failing step comes from rounding that MPPI's weights amplify or from a real difference. A format that
cannot express an op of the controller stops the run with one ``error:`` line naming the op.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import jax
import numpy as np

from compact_jax.deploy.runtimes import (
    IreeTarget,
    UnsupportedOpError,
    compile_iree,
    export_onnx,
    export_stablehlo,
    load_runtime,
    missing_runtimes,
)
from compact_jax.envs.rollout import episode
from compact_jax.io import atomic_write_bytes, atomic_write_json, atomic_write_text
from compact_jax.tdmpc.checkpoint import agent_env, default_checkpoint_path, load_agent
from compact_jax.tdmpc.controller import CONTROLLERS, controller_step, key_sequence
from compact_jax.tdmpc.model import TOLD, abstract_params, count_params
from compact_jax.tdmpc.planner import sequence_values
from compact_jax.tdmpc.rollout import policy_act
from experiments import cli

FORMATS = ("stablehlo", "onnx", "iree")
CROSS_TARGETS = {"rpi5": IreeTarget.raspberry_pi_5(), "rpi4": IreeTarget.raspberry_pi_4(),
                 "orin_nano": IreeTarget.jetson_orin_nano()}


def load_controller_model(model: str | os.PathLike | None):
    """``(cfg, params, info)`` of the agent checkpoint at ``model`` (dense or pruned; default: the shipped agent).

    ``info``: ``{"model", "params", "dense_params", "sparsity"}``; sparsity is removed parameters over the dense
    architecture's (COM-PACT's definition).
    """
    path = default_checkpoint_path() if model is None else Path(model)
    cfg, params = load_agent(path)
    dense_params = count_params(abstract_params(cfg.model.with_widths({})))
    n = count_params(params)
    info = {"model": cli.display_path(path), "params": n, "dense_params": dense_params,
            "sparsity": 1.0 - n / dense_params}
    return cfg, params, info


def recorded_observations(env, cfg, params, seed: int, steps: int) -> np.ndarray:
    """``steps`` observations ``(steps, H, W, 9)`` uint8 of one real episode from ``PRNGKey(seed)``, driven by the
    agent's policy network (in the agent's own env)."""
    run = jax.jit(lambda k: episode(env, policy_act(params, cfg), (), k, observe=lambda s, a: s.obs,
                                    length=steps)[1])
    return np.asarray(run(jax.random.key(seed)))


def recorded_inputs(step, observations: np.ndarray, seed: int) -> tuple[list[list[np.ndarray]], list[list]]:
    """The JAX step run through ``observations``: each step's inputs (the planner state chained) and outputs."""
    run = jax.jit(step.fn)
    keys = key_sequence(seed, len(observations))
    inputs = [step.initial_inputs(observations[0], keys[0])]
    outputs = []
    for t in range(len(observations)):
        outputs.append([np.asarray(x) for x in (run(*inputs[t]) if step.controller == "plan"
                                                  else (run(*inputs[t]),))])
        if t + 1 < len(observations):
            inputs.append(step.next_inputs(inputs[t], outputs[t], observations[t + 1], keys[t + 1]))
    return inputs, outputs


def differences(reference: list[list], outputs: list[list]) -> np.ndarray:
    """Largest absolute difference per step and output, shape ``(steps, outputs)`` (booleans compared as 0/1; a
    shape mismatch counts as ``inf``)."""
    table = np.zeros((len(reference), len(reference[0]) if reference else 0))
    for t, (ref_step, out_step) in enumerate(zip(reference, outputs)):
        for i, (r, o) in enumerate(zip(ref_step, out_step)):
            r, o = np.asarray(r, np.float64), np.asarray(o, np.float64)
            table[t, i] = np.inf if r.shape != o.shape else float(np.max(np.abs(r - o), initial=0.0))
    return table


def max_difference(reference: list[list], outputs: list[list]) -> float:
    """Largest absolute difference over every step and output."""
    return float(differences(reference, outputs).max(initial=0.0))


def export_all(step, example: list[np.ndarray], out: Path, formats, cross: list[str]) -> dict:
    """Write every requested format of ``step`` into ``out``; ``{format: {"path", "bytes", "export_s"}}`` plus the
    in-memory artifacts for the parity check."""
    report, artifacts = {}, {}
    start = time.perf_counter()
    exported = export_stablehlo(step.fn, *example)
    export_s = time.perf_counter() - start
    if "stablehlo" in formats:
        blob = exported.serialize()
        atomic_write_bytes(out / "controller.stablehlo", blob)
        atomic_write_text(out / "controller.mlir", exported.mlir_module())
        report["stablehlo"] = {"path": cli.display_path(out / "controller.stablehlo"), "bytes": len(blob),
                               "export_s": export_s}
        artifacts["stablehlo"] = jax.export.deserialize(blob).call
    if "onnx" in formats:
        start = time.perf_counter()
        model = export_onnx(step.fn, *example, input_names=step.input_names, output_names=step.output_names)
        atomic_write_bytes(out / "controller.onnx", model)
        report["onnx"] = {"path": cli.display_path(out / "controller.onnx"), "bytes": len(model),
                          "export_s": time.perf_counter() - start, "runtime": "onnxruntime"}
        artifacts["onnx"] = model
    if "iree" in formats:
        start = time.perf_counter()
        vmfb = compile_iree(exported)
        atomic_write_bytes(out / "controller.vmfb", vmfb)
        report["iree"] = {"path": cli.display_path(out / "controller.vmfb"), "bytes": len(vmfb), "target": "host",
                          "flags": IreeTarget.host().flags(), "export_s": time.perf_counter() - start,
                          "runtime": "iree-base-runtime (local-sync)"}
        artifacts["iree"] = vmfb
        for name in cross:
            start = time.perf_counter()
            blob = compile_iree(exported, CROSS_TARGETS[name])
            atomic_write_bytes(out / f"controller_{name}.vmfb", blob)
            report[f"iree_{name}"] = {"path": cli.display_path(out / f"controller_{name}.vmfb"), "bytes": len(blob),
                                      "flags": CROSS_TARGETS[name].flags(), "export_s": time.perf_counter() - start,
                                      "parity": "not run (compiled only; no such board here)"}
    return report, artifacts


FORMAT_RUNTIMES = {"stablehlo": "jax", "onnx": "onnxruntime", "iree": "iree"}


def check_parity(artifacts: dict, inputs: list, reference: list) -> dict:
    """Each format's outputs on the recorded inputs vs JAX's: ``{format: differences (steps, outputs)}``."""
    runners = {fmt: load_runtime(FORMAT_RUNTIMES[fmt], artifacts[fmt]) for fmt in FORMAT_RUNTIMES if fmt in artifacts}
    return {fmt: differences(reference, [run(*x) for x in inputs]) for fmt, run in runners.items()}


def value_parity(cfg, params, observations: np.ndarray, seed: int, formats) -> dict:
    """The planner's continuous part checked alone: Eq. 6's values of ``num_samples + num_pi_trajs`` random action
    sequences from each recorded observation, in each format against JAX.

    MPPI weights its elites by exp(τ·(V − V_max)) and keeps the top ``num_elites``, so a difference in V passes into
    the planning mean scaled by τ, and a near-tie at the last elite can change the set. ``elite_boundary_gap`` is
    JAX's V_(k) − V_(k+1) per observation: where it is below a format's difference in V, the formats may plan with
    different elites.
    """
    pc = cfg.planner
    n, k = pc.num_samples + pc.num_pi_trajs, pc.num_elites
    model = TOLD(cfg.model)

    def values(obs, actions, key_data):
        z = model.apply(params, obs, method=TOLD.encode)
        return sequence_values(params, z, actions, jax.random.wrap_key_data(key_data), cfg)

    rng = np.random.default_rng(seed)
    keys = key_sequence(seed + 1, len(observations))
    inputs = [[o, rng.uniform(-1.0, 1.0, (pc.horizon, n, cfg.model.action_dim)).astype(np.float32), key]
              for o, key in zip(observations, keys)]
    reference = [np.asarray(v) for v in map(jax.jit(values), *zip(*inputs))]
    exported = export_stablehlo(values, *inputs[0])
    build = {"stablehlo": lambda: exported.call, "onnx": lambda: export_onnx(values, *inputs[0]),
             "iree": lambda: compile_iree(exported)}
    ranked = [np.sort(v)[::-1] for v in reference]
    gaps = np.array([r[k - 1] - r[k] for r in ranked]) if k < n else np.full(len(ranked), np.inf)
    out = {"sequences": n, "observations": len(observations), "elites": k,
           "value_scale": float(np.median(np.abs(np.concatenate(reference)))),
           "elite_boundary_gap": {"min": float(gaps.min()), "median": float(np.median(gaps))}, "formats": {}}
    elite_set = [set(np.argsort(-v, kind="stable")[:k]) for v in reference]
    for fmt in formats:
        run = load_runtime(FORMAT_RUNTIMES[fmt], build[fmt]())
        got = [run(*x)[0] for x in inputs]
        diff = differences([[r] for r in reference], [[g] for g in got])[:, 0]
        out["formats"][fmt] = {
            "max_abs_difference": float(diff.max()),
            "max_relative_difference": float(max(np.max(np.abs(g - r) / np.maximum(np.abs(r), 1.0))
                                                 for g, r in zip(got, reference))),
            "observations_gap_below_difference": int((gaps <= diff).sum()),
            "elite_set_differs": int(sum(set(np.argsort(-g, kind="stable")[:k]) != e for g, e in zip(got, elite_set))),
        }
    return out


def build_parser():
    p = cli.parser("python -m experiments.export", __doc__)
    cli.add_out(p, "the exported files, recorded.npz and results.json")
    p.add_argument("--model", default=None,
                   help="agent checkpoint folder of the controller, e.g. OUT/pruned_model of an experiment "
                        "(default: the shipped agent)")
    p.add_argument("--controller", choices=CONTROLLERS, default="policy",
                   help="policy (obs -> action) or plan (one MPPI step with its state and key)")
    p.add_argument("--formats", nargs="+", choices=FORMATS, default=list(FORMATS),
                   help="formats to write (default: all three)")
    p.add_argument("--cross-compile", nargs="*", choices=sorted(CROSS_TARGETS), default=[],
                   help="also compile the IREE module for these boards (aarch64; compiled, not run)")
    cli.add_positive(p, "--steps", 8, "recorded observations (env steps) the parity check uses")
    p.add_argument("--tolerance", type=cli.non_negative_float, default=1e-5,
                   help="largest allowed |export - JAX| on any output")
    cli.add_seed(p, help="seed of the recorded episode and the planner keys")
    return p


def run(args) -> dict:
    if args.cross_compile and "iree" not in args.formats:
        raise ValueError("--cross-compile needs the iree format")
    missing = missing_runtimes([FORMAT_RUNTIMES[f] for f in args.formats])
    if missing:
        raise ValueError(f"missing packages {missing}: pip install 'compact_jax[deploy]'")
    cfg, params, info = load_controller_model(args.model)
    env = agent_env(args.model)  # default: the shipped agent's
    step = controller_step(cfg, params, args.controller)
    observations = recorded_observations(env, cfg, params, args.seed, args.steps)
    inputs, reference = recorded_inputs(step, observations, args.seed)
    out = cli.out_dir(args)
    try:
        report, artifacts = export_all(step, inputs[0], out, args.formats, args.cross_compile)
    except UnsupportedOpError as e:
        raise cli.fail(str(e)) from None
    parity = check_parity(artifacts, inputs, reference)
    for fmt, table in parity.items():
        report[fmt]["max_abs_difference"] = float(table.max(initial=0.0))
        report[fmt]["max_abs_difference_by_output"] = {n: float(table[:, i].max(initial=0.0))
                                                        for i, n in enumerate(step.output_names)}
        report[fmt]["steps_over_tolerance"] = int((table.max(axis=1, initial=0.0) > args.tolerance).sum())
        report[fmt]["parity_ok"] = report[fmt]["steps_over_tolerance"] == 0
    np.savez_compressed(out / "recorded.npz", **{f"input_{n}": np.stack([x[i] for x in inputs])
                                                  for i, n in enumerate(step.input_names)},
                        **{f"jax_{n}": np.stack([y[i] for y in reference]) for i, n in enumerate(step.output_names)})
    values = value_parity(cfg, params, observations, args.seed, args.formats) if args.controller == "plan" else None
    result = {
        "controller": args.controller,
        **info,
        "integrator": env.config.integrator,
        "inputs": [{"name": n, "shape": list(np.shape(x)), "dtype": str(np.asarray(x).dtype)}
                   for n, x in zip(step.input_names, inputs[0])],
        "outputs": [{"name": n, "shape": list(np.shape(y)), "dtype": str(np.asarray(y).dtype)}
                    for n, y in zip(step.output_names, reference[0])],
        "recorded": {"path": cli.display_path(out / "recorded.npz"), "steps": args.steps, "seed": args.seed},
        "tolerance": args.tolerance,
        "formats": report,
        **({} if values is None else {"value_parity": values}),
        "versions": package_versions(),
    }
    atomic_write_json(out / "results.json", result)
    print(f"[{args.controller}, {info['params']:,} params ({100 * info['sparsity']:.1f} % sparse), "
          f"{args.steps} recorded steps]")
    print(f"{'format':<16} {'bytes':>10} {'export (s)':>10} {'max |diff|':>11} {'steps > tol':>11}  parity")
    for fmt, r in report.items():
        err, over = r.get("max_abs_difference"), r.get("steps_over_tolerance")
        print(f"{fmt:<16} {r['bytes']:>10,} {r['export_s']:>10.1f} {'-' if err is None else f'{err:.1e}':>11} "
              f"{'-' if over is None else f'{over}/{args.steps}':>11}  "
              f"{'ok' if r.get('parity_ok') else r.get('parity', 'FAIL')}")
    if values is not None:
        print(f"Eq. 6 values alone ({values['sequences']} random sequences per observation, |V| ~ "
              f"{values['value_scale']:.0f}; JAX's gap at elite {values['elites']}: median "
              f"{values['elite_boundary_gap']['median']:.1e}, min {values['elite_boundary_gap']['min']:.1e}):")
        for fmt, v in values["formats"].items():
            print(f"  {fmt:<14} max |dV| {v['max_abs_difference']:.1e} (relative {v['max_relative_difference']:.1e}), "
                  f"elite set differs on {v['elite_set_differs']}/{values['observations']}")
    print(f"wrote {out / 'results.json'}")
    failed = [f for f, r in report.items() if r.get("parity_ok") is False]
    if failed:
        print(f"error: {failed} differ from JAX by more than --tolerance {args.tolerance:g}", file=sys.stderr)
        raise SystemExit(1)
    return result


def main(argv=None) -> dict:
    return cli.main(run, build_parser(), argv)


def package_versions(packages=("jax", "jaxlib", "jax2onnx", "onnxruntime", "iree-base-compiler",
                                "iree-base-runtime", "torch")) -> dict[str, str | None]:
    """The installed version of each package (``None`` when absent), for results files."""
    from importlib import metadata

    out = {}
    for pkg in packages:
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = None
    return out


if __name__ == "__main__":
    sys.exit(main() and 0)
