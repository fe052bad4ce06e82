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

Parity that means deployment (``--closed-loop-episodes K``, ``compact_jax.deploy.closed_loop``): every exported
step runs as the env's controller on K fresh verdict episodes beside JAX's, and the run passes when each format
gives the same verdict (certified, settled) as JAX at every start and a mean return within ``--return-tolerance``
of JAX's. Two correct runtimes round differently and their trajectories part after a few steps, so where the
first draws differ at a start, both sides replay it (``--verdict-draws``, each draw with fresh planner keys and the
weights moved a few float32 steps at random, as far as the planner's values move under the farthest format's
rounding: ``--draw-steps``) and the verdicts there differ only where the two sides' rates over their draws do
(Fisher's exact test, ``closed_loop_parity``). ``results.json["closed_loop"]`` also says where the
actions first part (> 1e-3) and how far apart they were before, and for each start whose first draws differ
(``differing_episodes``) which part of the certificate failed on each side, V's largest rise, the step it settles
at, and how many of each side's draws were certified. For the planner this replaces the per-step bound as the
pass/fail test (the per-step numbers are still reported); the policy keeps both. ``--rounding-control`` adds JAX's
own controller with every non-zero weight moved one float32 step (``nudged_params``) to the same episodes: a change
of rounding size and nothing else, so the verdicts *it* flips against JAX are what rounding
alone does to these episodes — the floor against which a runtime's flips are read (``results.json
["closed_loop"]["rounding_control"]``; reported, not a pass/fail test).
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time
from pathlib import Path

import jax
import numpy as np
from tqdm.auto import tqdm

from compact_jax.deploy.runtimes import (
    FORMAT_RUNTIMES,
    IreeTarget,
    UnsupportedOpError,
    compile_iree,
    export_onnx,
    export_stablehlo,
    load_controller_model,
    load_runtime,
    missing_runtimes,
    package_versions,
)
from compact_jax.deploy.closed_loop import EpisodeRunner, first_divergence
from compact_jax.envs.rollout import episode
from compact_jax.io import atomic_savez, atomic_write_bytes, atomic_write_json, atomic_write_text
from compact_jax.lyapunov.closed_loop import v_features, verdict_starts
from compact_jax.lyapunov.io import load_criteria, load_lyapunov, load_physical_criteria, lyapunov_path
from compact_jax.lyapunov.verdict import LYAPUNOV_TESTS, PHYSICAL_TESTS, VerdictConfig, episode_verdict, same_rate_p
from compact_jax.streams import episode_keys
from compact_jax.presets import from_preset, preset_names
from compact_jax.search.cache import TraceCache, cached
from compact_jax.search.planners import PLANNERS, planner_config
from compact_jax.tdmpc.checkpoint import agent_env, default_checkpoint_path, load_agent
from compact_jax.tdmpc.controller import CONTROLLERS, controller_kind, controller_step, key_sequence, policy_act
from compact_jax.tdmpc.model import TOLD
from compact_jax.tdmpc.planner import sequence_values
from experiments import cli

FORMATS = ("stablehlo", "onnx", "iree")
CROSS_TARGETS = {"rpi5": IreeTarget.raspberry_pi_5(), "rpi4": IreeTarget.raspberry_pi_4(),
                 "orin_nano": IreeTarget.jetson_orin_nano()}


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
        outputs.append([np.asarray(x) for x in (run(*inputs[t]) if step.plans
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
        model = runtime_artifact("onnx", step, example)
        atomic_write_bytes(out / "controller.onnx", model)
        report["onnx"] = {"path": cli.display_path(out / "controller.onnx"), "bytes": len(model),
                          "export_s": time.perf_counter() - start, "runtime": "onnxruntime"}
        artifacts["onnx"] = model
    if "iree" in formats:
        start = time.perf_counter()
        vmfb = runtime_artifact("iree", step, example, exported)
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


def runtime_artifact(fmt: str, step, example: list[np.ndarray], exported=None):
    """What ``load_runtime(FORMAT_RUNTIMES[fmt], ...)`` runs of ``step``, in memory: the deserialised StableHLO's
    ``call``, the ONNX model's bytes or the IREE module's (``exported``: the step's ``jax.export``, if made)."""
    if fmt == "onnx":
        return export_onnx(step.fn, *example, input_names=step.input_names, output_names=step.output_names)
    exported = export_stablehlo(step.fn, *example) if exported is None else exported
    return jax.export.deserialize(exported.serialize()).call if fmt == "stablehlo" else compile_iree(exported)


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

    def values_of(weights, obs, actions, key_data):
        z = model.apply(weights, obs, method=TOLD.encode)
        return sequence_values(weights, z, actions, jax.random.wrap_key_data(key_data), cfg)

    def values(obs, actions, key_data):
        return values_of(params, obs, actions, key_data)

    def relative_difference(got, reference):
        return float(max(np.max(np.abs(g - r) / np.maximum(np.abs(r), 1.0)) for g, r in zip(got, reference)))

    rng = np.random.default_rng(seed)
    keys = key_sequence(seed + 1, len(observations))
    inputs = [[o, rng.uniform(-1.0, 1.0, (pc.horizon, n, cfg.model.action_dim)).astype(np.float32), key]
              for o, key in zip(observations, keys)]
    reference = [np.asarray(v) for v in map(jax.jit(values), *zip(*inputs))]
    jitted = jax.jit(values_of)
    nudged = [relative_difference([np.asarray(jitted(w, *x)) for x in inputs], reference) for w in
              (nudged_params(params, np.random.default_rng([seed, VALUE_PARITY_STREAM, s]), s) for s in DRAW_STEPS)]
    exported = export_stablehlo(values, *inputs[0])
    build = {"stablehlo": lambda: exported.call, "onnx": lambda: export_onnx(values, *inputs[0]),
             "iree": lambda: compile_iree(exported)}
    ranked = [np.sort(v)[::-1] for v in reference]
    gaps = np.array([r[k - 1] - r[k] for r in ranked]) if k < n else np.full(len(ranked), np.inf)
    out = {"sequences": n, "observations": len(observations), "elites": k,
           "value_scale": float(np.median(np.abs(np.concatenate(reference)))),
           "elite_boundary_gap": {"min": float(gaps.min()), "median": float(np.median(gaps))},
           # how far JAX's own values move when every weight is nudged s float32 steps at random: the scale a
           # closed-loop draw's nudge is calibrated on (calibrated_draw_steps)
           "rounding_scale": {"steps": list(DRAW_STEPS), "max_relative_difference": nudged}, "formats": {}}
    elite_set = [set(np.argsort(-v, kind="stable")[:k]) for v in reference]
    for fmt in formats:
        run = load_runtime(FORMAT_RUNTIMES[fmt], build[fmt]())
        got = [run(*x)[0] for x in inputs]
        diff = differences([[r] for r in reference], [[g] for g in got])[:, 0]
        out["formats"][fmt] = {
            "max_abs_difference": float(diff.max()),
            "max_relative_difference": relative_difference(got, reference),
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
    p.add_argument("--planner", choices=PLANNERS, default="full",
                   help="with --controller plan: export the model's own planner (full, default) or "
                        "PlannerConfig.light() (3 x 268 samples, ~4x fewer FLOPs: for a board too slow for the full one)")
    p.add_argument("--formats", nargs="+", choices=FORMATS, default=list(FORMATS),
                   help="formats to write (default: all three)")
    p.add_argument("--cross-compile", nargs="*", choices=sorted(CROSS_TARGETS), default=[],
                   help="also compile the IREE module for these boards (aarch64; compiled, not run)")
    cli.add_positive(p, "--steps", 8, "recorded observations (env steps) the parity check uses")
    p.add_argument("--tolerance", type=cli.non_negative_float, default=1e-5,
                   help="largest allowed |export - JAX| on any output")
    cli.add_positive(p, "--closed-loop-episodes", 0,
                     "run each exported controller as the env's controller on this many fresh verdict episodes "
                     "(task + hold + push, compact_jax.lyapunov.verdict) beside JAX, and compare the per-episode "
                     "verdicts and the returns (default 0: off; for the planner this is the parity that counts)",
                     minimum=0)
    p.add_argument("--return-tolerance", type=cli.fraction, default=0.01,
                   help="closed loop: largest relative difference of the mean return from JAX's (default 0.01)")
    p.add_argument("--verdict", choices=preset_names(VerdictConfig), default="default",
                   help="closed loop: the verdict episodes' phases (default; tiny for tests)")
    p.add_argument("--dense", default=None,
                   help="closed loop: the dense agent whose V (DENSE/lyapunov) judges it (default: the shipped agent)")
    cli.add_positive(p, "--threads", os.cpu_count() or 1,
                     "closed loop: CPU threads of ONNX Runtime and IREE (default: this machine's cores; the "
                     "per-step parity check and the latency benchmark use 1)")
    cli.add_positive(p, "--verdict-draws", None,
                     "closed loop: where a format's verdict at a start differs from JAX's, both replay it this many "
                     "times in all, each draw with fresh planner keys and the weights moved --draw-steps float32 "
                     "steps at random (the same on both sides), and the "
                     "verdicts differ there only where the two sides' rates do (Fisher's exact test; default and "
                     "least: 5 at 95 %% confidence; 1: the first draws alone decide)")
    cli.add_positive(p, "--draw-steps", None,
                     "closed loop: float32 steps each weight of a replayed draw is moved (default: calibrated, the "
                     f"fewest of {', '.join(map(str, DRAW_STEPS))} that move the planner's Eq. 6 values as far as the "
                     "farthest format's rounding does; 1 for the policy)")
    p.add_argument("--rounding-control", action="store_true",
                   help="closed loop: also run JAX with every non-zero weight one float32 step up (a rounding-size change "
                        "of the same controller) on the same episodes, and report the verdicts it flips against JAX")
    p.add_argument("--resume", action="store_true",
                   help=f"closed loop: read back the episodes an earlier run of the same command finished "
                        f"(OUT/{CLOSED_LOOP_CACHE}/, keyed by the programs, starts, keys and settings) and run the rest")
    cli.add_seed(p, help="seed of the recorded episode, the planner keys and the closed-loop starts")
    cli.add_no_progress(p)
    return p


CLOSED_LOOP_STREAM = "export_closed_loop"  # the closed-loop parity's starts (compact_jax.streams)
VALUE_PARITY_STREAM = 12  # default_rng([seed, 12, steps]): value_parity's calibration nudges, apart from the draws'
CLOSED_LOOP_CACHE = "closed_loop_episodes"  # OUT/<this>/<digest>.npz: one finished episode of one runtime


def nudged_params(params, rng: np.random.Generator | None = None, steps: int = 1):
    """Every non-zero floating weight moved ``steps`` representable steps — towards +inf (``rng`` None: the rounding
    control), or up or down at random (``rng``: a closed-loop draw, ``closed_loop_parity``): the same controller up
    to a change of rounding size (a relative 6e-8 to 1.2e-7 per float32 weight and step). Exact zeros stay zero,
    and no weight is moved onto zero: a pruned unit's zero LayerNorm scale is what marks it removed
    (``KeptUnitsLayerNorm``)."""
    def nudge(w):
        w = np.asarray(w)
        if not np.issubdtype(w.dtype, np.floating):
            return w
        towards = np.asarray(np.inf if rng is None else np.where(rng.random(w.shape) < 0.5, -np.inf, np.inf), w.dtype)
        out = w
        for _ in range(steps):
            moved = np.nextafter(out, towards)
            out = np.where(moved == 0, out, moved)
        return np.where(w == 0, w, out)

    return jax.tree.map(nudge, params)


DRAW_STEPS = (1, 2, 4, 8, 16, 32, 64)  # the draws' weight nudges tried, in float32 steps; 64 is a relative ~1e-5


def calibrated_draw_steps(values: dict | None) -> int:
    """The float32 steps of a closed-loop draw's weight nudge (``closed_loop_parity``): the fewest in ``DRAW_STEPS``
    whose nudged JAX moves Eq. 6's values at least as far as the farthest format's do (``value_parity``'s
    ``rounding_scale``), so a draw perturbs the planner as much as an export's own rounding does; at most the
    largest (beyond it the difference is no longer rounding's, and the per-step numbers say so). 1 without
    values (the policy)."""
    if values is None:
        return 1
    target = max(v["max_relative_difference"] for v in values["formats"].values())
    scale = values["rounding_scale"]
    return next((s for s, d in zip(scale["steps"], scale["max_relative_difference"]) if d >= target), scale["steps"][-1])


CONTROL = "jax_one_ulp"  # the rounding control's runtime name


def closed_loop_parity(step, programs, env, args, out: Path, program: tuple, draw_steps: int = 1) -> dict:
    """Every format's step as the controller of ``env`` on ``--closed-loop-episodes`` verdict episodes, and JAX's
    (``jit`` of the step) on the same: per format, the starts whose verdict (certified, settled) differs from
    JAX's, the mean returns and their relative difference, and where the actions first part (> 1e-3).
    ``programs(draw)``: ``{name: make}`` of every side (``"jax"``, the formats, the rounding control), ``make()``
    loading its runtime of that draw (0: the exported controller itself).

    Two correct runtimes round differently, so their closed loops part after a few steps (1–66 on the Exp. II
    planner) and a start whose V sits at a threshold can be certified on one trajectory and not on the other: the
    first draw's verdict at such a start is rounding's, not the controller's. So where a side's first draw differs
    from JAX's at a start, both replay it ``--verdict-draws`` − 1 more times — draw ``r`` each side's own program
    made from the weights moved ``draw_steps`` float32 steps up or down at random (``nudged_params``), with the
    planner keys of draw ``r``, on the same start and push (the same nudge and keys on both sides) — and the start's
    verdicts differ only where the two sides' certified (or settled) rates over their draws do, by Fisher's exact
    test at the verdict's confidence (``draws_differ``): the draws sample the controller's own variability at that
    start (MPPI's noise and its rounding), which two runtimes of one controller share. ``verdict_differs`` counts
    those starts, ``first_draw_verdict_differs`` the raw flips. An export that changes the verdict at a start
    where JAX's is robust is still caught (5 of 5 against 0 of 5: p = 0.008); a start that is a coin toss on either
    side (3 of 5 against 2 of 5) is not called a difference. The draws must perturb the planner as much as an export's own rounding does, or a start that the
    export's rounding decides looks robust on both sides: a one-step nudge moves the Exp. I planner's Eq. 6 values
    by a relative 0.8–1.3e-6, IREE's rounding by 2.1e-6, ONNX Runtime's by 1.2e-6 (and at one-step draws one start
    was certified on 0 of 5 JAX draws and 5 of 5 IREE draws). So ``draw_steps`` is calibrated on those values
    (``calibrated_draw_steps``). A nudge alone, with the first draw's planner keys, did not sample anything: at
    that start JAX's two-step draws parted from JAX's first draw at steps 31–37, after the two sides had parted (at
    9), and each side's draws repeated its own early path (returns 777 five times against IREE's 932 and 940) — hence
    the fresh keys. Each replayed start's ``replays`` shows whether the draws sample: the step at which each later
    draw's actions part from its side's first draw's (a draw that parts only after the two sides have parted
    repeats its side's early choices), and every draw's return.

    Each finished episode is stored (``OUT/closed_loop_episodes/``, ``search.cache.TraceCache``) under the digest
    of what determines it: the side, the draw, the ``program`` it was exported from (params, config, controller,
    and the exporters' and runtimes' versions), the threads, the start, push, keys and length, and V. Under the
    full planner an episode is minutes of CPU, so ``--resume`` reads the finished ones back bit for bit and runs
    the rest; a fresh run clears the folder."""
    dense = default_checkpoint_path() if args.dense is None else Path(args.dense)
    ref_cfg, ref = load_agent(dense)
    lyap_cfg, v_variables, meta = load_lyapunov(lyapunov_path(dense), ref_params=ref)
    criteria, verdict = load_criteria(meta), from_preset(VerdictConfig, args.verdict)
    physical = load_physical_criteria(meta, args.controller)
    keys = episode_keys(args.seed, CLOSED_LOOP_STREAM, args.closed_loop_episodes)
    starts, signs, act_keys = verdict_starts(keys)
    starts, kicks = np.asarray(starts), verdict.branch_kicks(np.asarray(signs))
    runner = EpisodeRunner(env, v_features(ref, v_variables, ref_cfg, lyap_cfg))
    makers = {0: programs(0)}
    loaded = {}  # a runtime is loaded once, and only if one of its episodes is not stored
    cache = TraceCache(out / CLOSED_LOOP_CACHE)
    if not args.resume:
        cache.clear()  # a fresh run reads nothing of an older one
    task, trunk = env.episode_length, verdict.trunk_length(env.episode_length)
    shared = (v_variables, dataclasses.asdict(env.config), verdict.to_dict(), trunk)

    def played(name: str, i: int, draw: int = 0) -> dict[str, np.ndarray]:
        key = jax.random.fold_in(act_keys[i], draw) if draw else act_keys[i]  # a draw's planner keys are fresh

        def compute():
            if draw not in makers:
                makers[draw] = programs(draw)
            if (name, draw) not in loaded:
                loaded[name, draw] = makers[draw][name]()
            return runner.episode(step, loaded[name, draw], starts[i], kicks[i], key, trunk, verdict.branch_steps)
        threads = 0 if name in ("jax", "stablehlo", CONTROL) else args.threads
        nudge = draw_steps if draw else 0
        return cached(cache, ("closed-loop episode", name, draw, nudge, args.seed, *program, threads, starts[i],
                              kicks[i], key, *shared), compute)

    def judge(eps: list[dict]) -> dict[str, np.ndarray]:
        tr = {k: np.stack([e[k] for e in eps]) for k in eps[0]}
        j = episode_verdict(tr, criteria, physical, verdict, task)
        # the parity compares what a user signs: the gate's verdict ("certified") and the physical part's
        return {**j, "certified": j["gate"], "settled": j["physical"], "actions": tr["actions"]}

    judged = {}
    names = list(makers[0])
    with tqdm(total=len(names) * len(keys), desc="closed loop", unit="episode", disable=args.no_progress) as bar:
        for name in names:
            judged[name] = judge([played(name, i) for i in bar_range(bar, len(keys))])
    ref_j = judged["jax"]
    # the starts a side's first draw flips against JAX's: both sides replay them with more rounding draws
    flipped = {name: [int(i) for i in np.flatnonzero(verdicts_differ(ref_j, judged[name]))] for name in names
               if name != "jax"}
    replays = {("jax", i) for f in flipped.values() for i in f} | {(n, i) for n, f in flipped.items() for i in f}
    more = args.verdict_draws - 1
    # (name, start) -> {"certified", "settled", "return"}: (verdict_draws,), the first draw first; "parts": the step
    # each later draw's actions part from the first draw's (None: never)
    draws = {}
    with tqdm(total=more * len(replays), desc="replayed starts", unit="episode",
              disable=args.no_progress or not more * len(replays)) as bar:
        for name, i in sorted(replays) if more else ():
            extra = judge([played(name, i, r) for r in bar_range(bar, more, 1)])
            draws[name, i] = {**{k: np.concatenate([judged[name][k][i:i + 1], extra[k]])
                                 for k in ("certified", "settled", "return")},
                              "parts": [first_divergence(a, judged[name]["actions"][i], 1e-3) for a in extra["actions"]]}
    if cache.hits:
        print(f"resumed: {cache.hits} finished closed-loop episodes read back from {cache.root}")
    out = {"episodes": len(keys), "seed_stream": CLOSED_LOOP_STREAM, "verdict": verdict.to_dict(),
           "verdict_draws": args.verdict_draws, "draw_steps": draw_steps, "return_tolerance": args.return_tolerance,
           "threads": args.threads,
           "episodes_read_back": cache.hits,
           "jax": {"certified": int(ref_j["certified"].sum()), "settled": int(ref_j["settled"].sum()),
                   "return_mean": float(ref_j["return"].mean())}, "formats": {}}
    for name in names:
        if name == "jax":
            continue
        j = judged[name]
        rel = abs(float(j["return"].mean()) - out["jax"]["return_mean"]) / max(abs(out["jax"]["return_mean"]), 1e-9)
        parted = [first_divergence(j["actions"][i], ref_j["actions"][i], 1e-3) for i in range(len(keys))]
        differing = verdict_differences(ref_j, j, criteria.rise_tol, trunk + 1 - verdict.hold_steps)
        for d in differing:  # one draw a side: the flip is the verdict; more: the rates must differ
            i = d["episode"]
            d["draws"] = draws_differ(draws["jax", i], draws[name, i], verdict.confidence) if more else None
            if more:  # whether the draws sample: each parts from its side's first draw before the sides do
                d["replays"] = {"sides_part": parted[i],
                                "part_from_first_draw": {"jax": draws["jax", i]["parts"],
                                                         "runtime": draws[name, i]["parts"]},
                                "returns": {"jax": draws["jax", i]["return"].tolist(),
                                            "runtime": draws[name, i]["return"].tolist()}}
        side = {
            "certified": int(j["certified"].sum()), "settled": int(j["settled"].sum()),
            "verdict_differs": sum(d["draws"] is None or d["draws"]["differs"] for d in differing),
            "first_draw_verdict_differs": len(differing),
            "differing_episodes": differing,
            "return_mean": float(j["return"].mean()), "return_relative_difference": rel,
            "episode_return_max_abs_difference": float(np.max(np.abs(j["return"] - ref_j["return"]))),
            "first_step_actions_part": parted,
            "never_part": int(sum(d is None for d in parted)),
            "max_action_difference_before_parting": max(
                (float(np.max(np.abs(j["actions"][i][:d] - ref_j["actions"][i][:d]))) for i, d in
                 enumerate(trunk if d is None else d for d in parted) if d > 0), default=0.0),
        }
        same = side["verdict_differs"] == 0 and rel <= args.return_tolerance
        if name == CONTROL:  # the floor a runtime's flips are read against, not a pass/fail test
            out["rounding_control"] = {"what": "JAX's controller with every non-zero weight one float32 step up "
                                               "(experiments.export.nudged_params)",
                                       **side, "same_verdicts_and_return": same}
        else:
            out["formats"][name] = {**side, "ok": same}
    return out


def bar_range(bar, n: int, start: int = 0):
    """``range(start, start + n)``, one step of the progress ``bar`` per item."""
    for i in range(start, start + n):
        yield i
        bar.update(1)


def verdicts_differ(reference: dict, other: dict) -> np.ndarray:
    """Per episode: the verdict (certified, settled) of two ``episode_verdict``s differs."""
    return ((np.asarray(reference["certified"]) != np.asarray(other["certified"]))
            | (np.asarray(reference["settled"]) != np.asarray(other["settled"])))


def draws_differ(reference: dict[str, np.ndarray], other: dict[str, np.ndarray], confidence: float) -> dict:
    """Two sides' draws at one start (``{"certified", "settled"}``: booleans, one per draw): how many of each were
    certified and settled, and Fisher's exact p-value of each count against the other side's (``same_rate_p``);
    ``differs``: a p-value is below ``(1 − confidence) / 2`` (Bonferroni over the two rates) — the rates differ,
    not just the draws. The draws are paired (draw ``r`` has the same weights on both sides), which Fisher's test
    ignores: that makes it conservative, never eager."""
    counts = {who: {"draws": len(d["certified"]), **{k: int(np.sum(d[k])) for k in ("certified", "settled")}}
              for who, d in (("jax", reference), ("runtime", other))}
    p = {k: same_rate_p(counts["jax"][k], counts["jax"]["draws"], counts["runtime"][k], counts["runtime"]["draws"])
         for k in ("certified", "settled")}
    return {**counts, "p": p, "differs": min(p.values()) < (1.0 - confidence) / 2}


def fewest_draws(confidence: float) -> int:
    """The fewest draws a side with which ``draws_differ`` can ever call two rates apart (all certified against
    none): 5 at 95 %."""
    n = 1
    while not draws_differ({"certified": np.ones(n, bool), "settled": np.ones(n, bool)},
                           {"certified": np.zeros(n, bool), "settled": np.ones(n, bool)}, confidence)["differs"]:
        n += 1
    return n


def verdict_differences(reference: dict, other: dict, rise_tol: float, settle_by: int) -> list[dict]:
    """The episodes whose verdict (certified, settled) differs between two ``episode_verdict``s (JAX's and a
    runtime's), each side with the parts of the certificate that failed, V's largest rise (beside the tolerance τ,
    ``rise_tol``) and the step from which V stays in the band before the push (beside ``settle_by``, the last step
    the hold phase allows): where both sides' numbers sit at a threshold, the flip is the verdict's own sensitivity
    to rounding, not a broken export."""
    def side(judged, i):
        return {"certified": bool(judged["certified"][i]), "settled": bool(judged["settled"][i]),
                "failed": [k for k in dict.fromkeys(PHYSICAL_TESTS + LYAPUNOV_TESTS) if not judged[k][i]],
                "max_rise": float(judged["max_rise"][i]),
                "violations": int(judged["violations"][i]), "settle_step": int(judged["settle_step"][i])}

    differs = verdicts_differ(reference, other)
    return [{"episode": int(i), "rise_tol": float(rise_tol), "settle_by": int(settle_by), "jax": side(reference, i),
             "runtime": side(other, i)} for i in np.flatnonzero(differs)]


def run(args) -> dict:
    if args.cross_compile and "iree" not in args.formats:
        raise ValueError("--cross-compile needs the iree format")
    if args.rounding_control and not args.closed_loop_episodes:
        raise ValueError("--rounding-control needs --closed-loop-episodes")
    if args.verdict_draws is not None and not args.closed_loop_episodes:
        raise ValueError("--verdict-draws needs --closed-loop-episodes")
    if args.draw_steps is not None and not args.closed_loop_episodes:
        raise ValueError("--draw-steps needs --closed-loop-episodes")
    fewest = fewest_draws(from_preset(VerdictConfig, args.verdict).confidence)
    args.verdict_draws = fewest if args.verdict_draws is None else args.verdict_draws
    if 1 < args.verdict_draws < fewest:
        raise ValueError(f"--verdict-draws {args.verdict_draws} can never show two rates apart (Fisher's exact test "
                         f"at the verdict's confidence needs >= {fewest} draws a side); 1 lets the first draws decide")
    missing = missing_runtimes([FORMAT_RUNTIMES[f] for f in args.formats])
    if missing:
        raise ValueError(f"missing packages {missing}: pip install 'compact_jax[deploy]'")
    if args.planner != "full" and not controller_kind(args.controller).plans:
        raise ValueError("--planner needs --controller plan")
    cfg, params, info = load_controller_model(args.model)
    cfg = dataclasses.replace(cfg, planner=planner_config(args.planner, cfg.planner))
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
    atomic_savez(out / "recorded.npz", compressed=True,
                 **{f"input_{n}": np.stack([x[i] for x in inputs]) for i, n in enumerate(step.input_names)},
                 **{f"jax_{n}": np.stack([y[i] for y in reference]) for i, n in enumerate(step.output_names)})
    plans = controller_kind(args.controller).plans
    values = value_parity(cfg, params, observations, args.seed, args.formats) if plans else None
    draw_steps = calibrated_draw_steps(values) if args.draw_steps is None else args.draw_steps
    program = (params, dataclasses.asdict(cfg), args.controller, package_versions(),  # what the artifacts are made of
               IreeTarget.host().flags())
    def programs(draw: int) -> dict:
        """Every side's runtime maker of closed-loop draw ``draw`` (``closed_loop_parity``): 0 the controller and its
        artifacts as exported; ``r`` > 0 made anew from the weights nudged at random (seeded by ``--seed`` and r)."""
        weights = params if draw == 0 else nudged_params(params, np.random.default_rng([args.seed, draw]), draw_steps)
        own = step if draw == 0 else controller_step(cfg, weights, args.controller)
        made = (lambda fmt: artifacts[fmt]) if draw == 0 else (lambda fmt: runtime_artifact(fmt, own, inputs[0]))
        control = controller_step(cfg, nudged_params(weights), args.controller) if args.rounding_control else None
        return {"jax": lambda: load_runtime("jax", own.fn),
                **{fmt: (lambda fmt=fmt: load_runtime(FORMAT_RUNTIMES[fmt], made(fmt), args.threads))
                   for fmt in FORMAT_RUNTIMES if fmt in artifacts},
                **({} if control is None else {CONTROL: lambda: load_runtime("jax", control.fn)})}

    loop = (closed_loop_parity(step, programs, env, args, out, program, draw_steps) if args.closed_loop_episodes
            else None)
    result = {
        "controller": args.controller,
        **({"planner": args.planner, "planner_settings": dataclasses.asdict(cfg.planner)}
           if controller_kind(args.controller).plans else {}),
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
        **({} if loop is None else {"closed_loop": loop}),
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
        scale = values["rounding_scale"]
        print("  JAX, weights nudged s float32 steps: " + ", ".join(
            f"s={s} {d:.1e}" for s, d in zip(scale["steps"], scale["max_relative_difference"])))
    if loop is not None:
        j = loop["jax"]
        print(f"closed loop, {loop['episodes']} fresh verdict episodes: JAX certified {j['certified']}, settled "
              f"{j['settled']}, return {j['return_mean']:.1f}; replayed draws nudge the weights "
              f"{loop['draw_steps']} float32 step(s)")
        for fmt, r in {**loop["formats"], **({CONTROL: loop["rounding_control"]} if "rounding_control" in loop
                                             else {})}.items():
            print(f"  {fmt:<14} certified {r['certified']}, verdict differs on {r['verdict_differs']}, return "
                  f"{r['return_mean']:.1f} ({100 * r['return_relative_difference']:.2f} % off), actions never part "
                  f"on {r['never_part']}/{loop['episodes']} -> {_loop_mark(fmt, r)}")
            for d in r["differing_episodes"]:  # which part of the certificate each side failed, and by how much
                print(f"    episode {d['episode']}, first draw: " + "; ".join(
                    f"{who} {'certified' if e['certified'] else 'rejected (' + ', '.join(e['failed']) + ')'}, "
                    f"max rise {e['max_rise']:.2f}, V in band from step {e['settle_step']}"
                    for who, e in (("jax", d["jax"]), (fmt, d["runtime"])))
                      + f" (tau {d['rise_tol']:.2f}, in band by step {d['settle_by']})")
                if d["draws"] is not None:
                    c = d["draws"]
                    print(f"      {c['jax']['draws']} rounding draws a side: certified jax {c['jax']['certified']}, "
                          f"{fmt} {c['runtime']['certified']} (Fisher p {c['p']['certified']:.2f}); settled jax "
                          f"{c['jax']['settled']}, {fmt} {c['runtime']['settled']} (p {c['p']['settled']:.2f}) -> "
                          f"{'the rates differ' if c['differs'] else 'same rates'}")
    print(f"wrote {out / 'results.json'}")
    # a planning controller is judged by its behaviour in the loop where that was run (module docstring)
    failed = [f for f, r in report.items() if r.get("parity_ok") is False and not (plans and loop is not None)]
    if loop is not None:
        failed += [f"{f} (closed loop)" for f, r in loop["formats"].items() if not r["ok"]]
    if failed:
        print(f"error: {failed} differ from JAX by more than --tolerance {args.tolerance:g}", file=sys.stderr)
        raise SystemExit(1)
    return result


def _loop_mark(name: str, row: dict) -> str:
    if name == CONTROL:  # the control is the floor a runtime's flips are read against, not a test
        return "same as JAX" if row["same_verdicts_and_return"] else "differs from JAX (rounding alone)"
    return "ok" if row["ok"] else "FAIL"


def main(argv=None) -> dict:
    return cli.main(run, build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main() and 0)
