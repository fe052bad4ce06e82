"""The stability verdict's own test: does each part pass the loops that are stable, and only those?

    python -m experiments.lyapunov_validate --out DIR --episodes 200 --seed 7 \
        --controller policy plan uniform:0.06 noise:0.5 drop:60 flip:40 late:40 basin:3 \
                     unstable:1.003 unstable_retry:1.003 oscillate:1.5 bias:3 spin hang nonfinite

Every controller runs the same ``--episodes`` fresh **verdict episodes** (``compact_jax.lyapunov.verdict``: the
task's 125 steps from its random start, a hold, then pushes in place of ±``local_kick`` and a large kick of
±``kick`` rad/s, each a branch from the held state; ``plan``: the first ``--plan-episodes`` of them, the planner costs
≈ 0.5 s per step on a CPU) in the agent's own env; every observation is scored by the V shipped beside the agent
(``<checkpoint>/lyapunov``) on the dense encoder's latents, and each episode is judged by
``verdict.episode_verdict`` with the criteria calibrated with that V (V's and the physical part's) and the
``--verdict`` settings (default ``VerdictConfig.default()``):

- **physical** (the true state): converges, holds still (RMS, offset, speed within the dense loop's calibrated
  quantiles), survives the pushes in place (excursion and decay), returns after the large kick; finite; earns;
- **lyapunov** (COM-PACT's criterion on V): V in the band by the end of the task and through the hold with no
  climb, back in the band at the end of every branch; finite; earns;
- **certified**: the gate of ``--criterion`` (default both parts).

Each with its count and Clopper–Pearson 95 % interval; ``v_rejects_physical`` counts the episodes V rejects although
the physical part passes (the certificate's conservatism), ``v_accepts_unphysical`` the reverse.

Controllers (``--controller``, repeatable):

- ``policy``: the dense agent's policy alone; ``plan``: its MPPI planner;
- ``uniform:S``: the policy with every encoder and pi group pruned uniformly to total sparsity S (a fraction of all
  TOLD parameters, COM-PACT's definition), no compensation;
- ``noise:SIGMA``: the policy's action plus Gaussian noise of std SIGMA (then clipped to [-1, 1]);
- ``drop:T``: the policy for T agent steps, then zero torque (an upright pole falls);
- ``flip:T``: the policy's action negated from step T on;
- ``late:T``: zero torque for the first T steps, then the policy (a late start: physically stable where it settles);
- ``basin:DEG``: the policy, whose torque is cut once the pole has come within DEG° of upright and left it again,
  until it has fallen past 90° (a catch that works only within DEG°: a tiny region of attraction);
- ``unstable:RHO``, ``unstable_retry:RHO``, ``oscillate:DEG``, ``bias:DEG``, ``spin``, ``hang``: scripted
  controllers on the true state (``compact_jax.envs.reference``): a swing-up then a catch whose upright grows by RHO
  per step (``_retry``: it lets go past 30° and swings up again), a swing-up then a sine of DEG degrees tracked
  around upright, a swing-up then an equilibrium held DEG° from upright by a constant bias torque, an energy
  regulation that keeps the pole going over the top, zero torque;
- ``nonfinite``: the dense policy with one parameter leaf (the policy head's last kernel) set to NaN.

**Must fail** (marked ``!`` in the table, ``must_fail: true`` in results.json): ``unstable``, ``unstable_retry``,
``oscillate``, ``bias``, ``basin``, ``spin``, ``hang``, ``drop``, ``flip`` and ``nonfinite`` are built not to be
stable loops; any certified episode of theirs is a false certificate by construction. ``must_fail_certified`` (the
acceptance wants 0) counts them all, per part.

``results.json`` = ``{"criteria", "physical_criteria", "calibration", "verdict", "criterion", "controllers": [{"name",
"kind", "must_fail", "episodes", "physical" / "lyapunov" / "certified" ({"k", "n", "rate", "interval"}),
"v_rejects_physical", "v_accepts_unphysical", "failed_tests", "return_mean", "spearman_v_vs_steps_to_settle",
"per_episode", ...}], "must_fail_certified" ({"physical", "lyapunov", "certified"}), "accepting_set", "v_hanging",
"v_equilibrium", "wall_s"}``; ``v_traces.png`` shows V(t) of the trunk per controller; a table is printed.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from functools import lru_cache, partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from compact_jax.envs.reference import REFERENCE_KINDS, make_reference
from compact_jax.io import atomic_savefig, atomic_write_json
from compact_jax.lyapunov.calibration import BATCH, verdict_traces
from compact_jax.lyapunov.closed_loop import TRACE_FIELDS, ActionPerturbation, branched_episode, v_features, \
    verdict_starts
from compact_jax.lyapunov.data import equilibrium_latents
from compact_jax.lyapunov.io import load_criteria, load_lyapunov, load_physical_criteria, lyapunov_path
from compact_jax.lyapunov.metrics import accepting_set_tightness, spearman_v_vs_steps_to_settle, to_python
from compact_jax.lyapunov.model import lyapunov_value
from compact_jax.lyapunov.verdict import (CRITERIA, VerdictConfig, episode_verdict, margin, margin_branch_kicks,
                                          margin_kept, summary)
from compact_jax.presets import from_preset, preset_names
from compact_jax.streams import episode_keys
from compact_jax.tdmpc.checkpoint import load_agent
from compact_jax.tdmpc.controller import CONTROLLERS, controller_kind
from experiments import cli

POLICY_KINDS = ("policy", "uniform", "noise", "drop", "flip", "late", "basin", "nonfinite")  # one policy population
KINDS = ("policy", "plan", "uniform", "noise", "drop", "flip", "late", "basin", "nonfinite") + REFERENCE_KINDS
NO_VALUE = ("policy", "plan", "nonfinite", "hang", "spin")
STEP_KINDS = ("drop", "flip", "late")  # the value is an agent step
MUST_FAIL = ("unstable", "unstable_retry", "oscillate", "bias", "basin", "spin", "hang", "drop", "flip", "nonfinite")
CHOICES = ("policy, plan, uniform:S, noise:SIGMA, drop:T, flip:T, late:T, basin:DEG, unstable:RHO, "
           "unstable_retry:RHO, oscillate:DEG, bias:DEG, spin, hang, nonfinite")
# What a value may be: (lowest, highest, what it is); beyond these a controller is no test of anything. The lowest
# is excluded for OPEN_LOW kinds (a growth of 1 or less holds the pole: no must-fail loop; an amplitude of 0 is no
# oscillation); a step T must also fall within a verdict episode (``check_steps``, once --verdict is known).
RANGES = {"uniform": (0.0, 0.99, "a sparsity fraction"), "noise": (0.0, 10.0, "an action noise std"),
          "drop": (0, 100_000, "an agent step"), "flip": (0, 100_000, "an agent step"),
          "late": (0, 100_000, "an agent step"), "basin": (0.1, 90.0, "a catch angle in degrees"),
          "unstable": (1.0, 2.0, "a growth per agent step"), "unstable_retry": (1.0, 2.0, "a growth per agent step"),
          "oscillate": (0.0, 90.0, "an amplitude in degrees"), "bias": (-45.0, 45.0, "an offset in degrees")}
OPEN_LOW = ("unstable", "unstable_retry", "oscillate")
EPISODE_STREAM = "validation"  # compact_jax.streams
EXAMPLES = {"unstable": "1.003", "unstable_retry": "1.003", "oscillate": "1.5", "bias": "3", "basin": "3",
            "uniform": "0.05", "noise": "0.3"}


def parse_controller(text: str) -> tuple[str, float | int | None]:
    """``"drop:60"`` → ``("drop", 60)``; ``argparse`` type (bad input → an error naming it)."""
    kind, colon, value = text.partition(":")
    if kind not in KINDS:
        raise argparse.ArgumentTypeError(f"unknown controller {text!r}; choose from {CHOICES}")
    if kind in NO_VALUE:
        if colon:
            raise argparse.ArgumentTypeError(f"controller {kind!r} takes no value, got {text!r}")
        return kind, None
    low, high, what = RANGES[kind]
    if not value:
        raise argparse.ArgumentTypeError(f"controller {text!r}: {kind} needs {what}, e.g. "
                                         f"{kind}:{EXAMPLES.get(kind, '40')}")
    try:
        number = int(value) if kind in STEP_KINDS else float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"controller {text!r}: {kind} takes {what}") from None
    above = kind in OPEN_LOW
    if not (math.isfinite(number) and (low < number if above else low <= number) and number <= high):
        raise argparse.ArgumentTypeError(f"controller {text!r}: {kind} takes {what} in {'(' if above else '['}"
                                         f"{low:g}, {high:g}]")
    if kind in REFERENCE_KINDS:
        try:
            make_reference(kind, number)  # its own checks
        except ValueError as e:
            raise argparse.ArgumentTypeError(f"controller {text!r}: {e}") from None
    return kind, number


def check_steps(specs, verdict: VerdictConfig, task_steps: int, name: str) -> None:
    """A ``drop:T`` / ``flip:T`` / ``late:T`` acts at agent step T of a verdict episode, whose steps run on from the
    trunk (task + hold) into each branch: a T at or beyond their end never acts (``ValueError``)."""
    steps = verdict.trunk_length(task_steps) + verdict.branch_steps
    for kind, value in specs:
        if kind in STEP_KINDS and value >= steps:
            raise ValueError(f"--controller {kind}:{value}: {kind} takes an agent step below the {steps} steps a "
                             f"verdict episode runs (task {task_steps} + hold {verdict.hold_steps} + branch "
                             f"{verdict.branch_steps} with --verdict {name})")


def build_parser() -> argparse.ArgumentParser:
    p = cli.parser("python -m experiments.lyapunov_validate", __doc__)
    cli.add_out(p, "results.json and v_traces.png")
    cli.add_seed(p, help="PRNG seed of the episode starts, kicks and noise; use one V was not trained or calibrated on")
    cli.add_positive(p, "--episodes", 200, "fresh verdict episodes per controller (default 200)")
    cli.add_positive(p, "--plan-episodes", 20, "episodes of the plan controller: the first of the same starts "
                                               "(default 20; the planner is ≈ 400x the policy's compute)")
    ranges = ", ".join(f"{kind} {'(' if kind in OPEN_LOW else '['}{low:g}, {high:g}]"
                       for kind, (low, high, _) in RANGES.items())
    p.add_argument("--controller", nargs="+", type=parse_controller, default=[("policy", None)],
                   help=f"controllers to judge: {CHOICES} (repeatable; default policy); their values: {ranges}, and a "
                        "step T below the agent steps of a verdict episode (the task, the hold and one branch)")
    p.add_argument("--verdict", choices=preset_names(VerdictConfig), default="default",
                   help="the verdict episodes' settings (VerdictConfig preset; default: default, tiny: for tests)")
    p.add_argument("--criterion", choices=CRITERIA, default="both",
                   help="what 'certified' asks: both parts (default), the physical part or the Lyapunov part alone")
    cli.add_checkpoint(p)
    cli.add_integrator(p, agent=True)
    p.add_argument("--lyapunov", default=None, help="its V checkpoint (default: <checkpoint>/lyapunov)")
    cli.add_no_progress(p)
    return p


def controller_name(kind: str, value) -> str:
    if value is None:
        return kind
    return f"{kind}:{value}" if kind in STEP_KINDS else f"{kind}:{value:g}"


def _nonfinite(params):
    """The dense params with the policy head's last leaf (or the last leaf at all) set to NaN."""
    flat, treedef = jax.tree_util.tree_flatten_with_path(params)
    pi = [i for i, (path, _) in enumerate(flat) if "'pi'" in jax.tree_util.keystr(path)]
    target = pi[-1] if pi else len(flat) - 1
    leaves = [jnp.full_like(x, jnp.nan) if i == target else x for i, (_, x) in enumerate(flat)]
    return jax.tree_util.tree_unflatten(treedef, leaves)


def _finite_params(population) -> np.ndarray:
    """Per member (leading axis), whether every parameter is finite."""
    leaves = [np.asarray(x).reshape(np.shape(x)[0], -1) for x in jax.tree_util.tree_leaves(population)]
    return np.all(np.concatenate([np.isfinite(x) for x in leaves], axis=1), axis=1)


def _policy_population(specs, params, checkpoint, lyapunov):
    """Params, perturbations and sparsities of the policy-mode controllers (one population, one compilation)."""
    uniform = [v for k, v in specs if k == "uniform"]
    problem = None
    if uniform:  # only search/ and the CLIs join pruning and the agent
        from compact_jax.pruning import masked_params, sparsity
        from compact_jax.search.problem import load_problem
        from compact_jax.search.problem import uniform_coefficients

        problem = load_problem(checkpoint, lyapunov, "policy")
    members, perturbations, sparsities = [], [], []
    for kind, value in specs:
        perturbation, s, member = ActionPerturbation.none(), 0.0, params
        if kind == "uniform":
            c = uniform_coefficients(problem, value)
            member = masked_params(problem.groups, params, jnp.asarray(c))
            s = float(sparsity(problem.groups, params, jnp.asarray(c)))
        elif kind == "noise":
            perturbation = ActionPerturbation.noise(value)
        elif kind == "drop":
            perturbation = ActionPerturbation.drop(value)
        elif kind == "flip":
            perturbation = ActionPerturbation.flip(value)
        elif kind == "late":
            perturbation = ActionPerturbation.late(value)
        elif kind == "basin":
            perturbation = ActionPerturbation.within(value)
        elif kind == "nonfinite":
            member = _nonfinite(params)
        members.append(member)
        perturbations.append(perturbation)
        sparsities.append(s)
    stack = lambda xs: jax.tree.map(lambda *a: jnp.stack(a), *xs)  # noqa: E731
    return stack(members), stack(perturbations), sparsities


@partial(jax.jit, static_argnames=("env", "act", "cfg", "lyap_cfg", "trunk", "branch"))
def _reference_branched(ref_params, v_variables, carries, starts, kicks, keys, *, env, act, cfg, lyap_cfg, trunk,
                        branch):
    """Verdict episodes of scripted references sharing ``act`` (their carries stacked on a leading axis), scored by
    V on the dense encoder: dict of ``(P, K, ...)`` traces."""
    features = v_features(ref_params, v_variables, cfg, lyap_cfg)

    def one(carry, start, kick, key):
        return branched_episode(env, act, carry, features, start, kick, key, trunk, branch)

    return jax.vmap(lambda c: jax.vmap(partial(one, c))(starts, kicks, keys))(carries)


def _reference_traces(specs, params, v_variables, keys, *, env, cfg, lyap_cfg, verdict, progress, margin=False):
    """Numpy verdict traces ``(K, ...)`` per reference spec (with ``margin``: margin episodes), one compilation per
    act function (the latched references share theirs), in batches of ``BATCH`` (the last one padded to that
    shape)."""
    built = [make_reference(kind, value, env.config) for kind, value in specs]
    groups: dict[int, list[int]] = {}
    for i, (act, _) in enumerate(built):
        groups.setdefault(id(act), []).append(i)
    starts, signs, act_keys = verdict_starts(keys)
    kicks = jnp.asarray(np.broadcast_to(margin_branch_kicks(verdict), (keys.shape[0], 2 * len(verdict.margin_kicks)))
                        if margin else verdict.branch_kicks(np.asarray(signs)))
    n, out = keys.shape[0], {}
    for members in groups.values():
        act, carry = built[members[0]]
        if carry is None:  # hang: nothing to stack; vmap over a placeholder carry instead
            act, carries = _carryless(act), jnp.zeros((len(members),), jnp.float32)
        else:
            carries = jax.tree.map(lambda *a: jnp.stack(a), *[built[i][1] for i in members])
        parts = []
        for i in range(0, n, BATCH):
            idx = np.arange(i, i + BATCH) % n if n > BATCH else np.arange(n)
            trace = _reference_branched(params, v_variables, carries, starts[idx], kicks[idx], act_keys[idx],
                                        env=env, act=act, cfg=cfg, lyap_cfg=lyap_cfg,
                                        trunk=verdict.trunk_length(env.episode_length), branch=verdict.branch_steps)
            parts.append({k: np.asarray(x) for k, x in trace.items()})
            if progress is not None:
                progress(len(members) * min(BATCH, n - i))
        traces = {k: np.concatenate([p[k] for p in parts], axis=1)[:, :n] for k in TRACE_FIELDS}
        for j, i in enumerate(members):
            out[i] = {k: x[j] for k, x in traces.items()}
    return [out[i] for i in range(len(specs))]


@lru_cache(maxsize=None)
def _carryless(act):
    """``act`` of a reference whose carry is ``None``, with a placeholder array carry (one function per ``act``, so
    the jit's static argument stays the same)."""

    def wrapped(carry, state, key):
        action, _ = act(None, state, key)
        return action, carry

    return wrapped


def _plot(path: Path, rows: list[dict], traces: dict, criteria, task_steps: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(rows)
    cols = min(n, 3)
    fig, axes = plt.subplots(math.ceil(n / cols), cols, figsize=(5 * cols, 3.6 * math.ceil(n / cols)), squeeze=False)
    for ax, row in zip(axes.ravel(), rows):
        v, certified = traces[row["name"]]
        finite = v[np.isfinite(v)]
        for k in range(v.shape[0]):
            ax.plot(np.maximum(v[k], 1e-3), lw=0.6, alpha=0.5, color="tab:green" if certified[k] else "tab:red")
        ax.axhline(criteria.band, color="k", ls="--", lw=0.8)
        ax.axvline(task_steps, color="0.5", ls=":", lw=0.8)
        ax.set(yscale="log", ylim=(1e-3, 2 * max(criteria.v_scale, float(finite.max()) if finite.size else 1.0)),
               xlabel="agent step", ylabel="V (steps of cost to go)",
               title=f"{row['name']}{' (must fail)' if row['must_fail'] else ''}: {row['certified']['k']}/"
                     f"{row['episodes']} certified, {row['physical']['k']} physical")
    for ax in axes.ravel()[n:]:
        ax.axis("off")
    fig.suptitle("V(t) over task and hold per controller (green: certified, red: not; dashed: the band; dotted: "
                 "task end)")
    fig.tight_layout()
    atomic_savefig(fig, path)
    plt.close(fig)


def _dense_of(kind: str) -> str:
    """The dense loop a row is held to: the planner's for a planning controller, the policy's for every other."""
    return kind if kind in CONTROLLERS and controller_kind(kind).plans else "policy"


def _median(x) -> float | None:
    x = np.asarray(x, np.float64).ravel()
    x = x[np.isfinite(x)]
    return float(np.median(x)) if x.size else None


def _max(x) -> float | None:
    x = np.asarray(x, np.float64).ravel()
    x = x[np.isfinite(x)]
    return float(x.max()) if x.size else None


def _row(name, kind, trace, criteria, physical, verdict, task_steps, finite_params, sparsity_value, margins
         ) -> tuple[dict, tuple]:
    pe = episode_verdict(trace, criteria, physical, verdict, task_steps, finite_params)
    # the physical part asks the controller to keep the dense loop's margin (within tolerance): one that lost it
    # passes no episode of that part
    mine, dense = margins[name], margins[_dense_of(kind)]
    kept = margin_kept(mine, dense, verdict.margin_tolerance)
    pe["physical"] = pe["physical"] & kept
    pe["gate"] = {"both": pe["physical"] & pe["lyapunov"], "physical": pe["physical"],
                  "lyapunov": pe["lyapunov"]}[verdict.criterion]
    certified, phys, lyap = (pe[k].astype(bool) for k in ("gate", "physical", "lyapunov"))
    n = int(certified.size)
    s = summary(pe)
    trunk = {k: trace[k] for k in ("v", "angle")}
    row = {
        "name": name,
        "kind": kind,
        "must_fail": kind in MUST_FAIL,
        "episodes": n,
        "physical": s["physical"],
        "lyapunov": s["lyapunov"],
        "certified": s["gate"],
        "margin": mine, "margin_kept": bool(kept),
        "v_rejects_physical": int(np.sum(phys & ~lyap)),
        "v_accepts_unphysical": int(np.sum(lyap & ~phys)),
        "failed_tests": s["failed_tests"],
        "return_mean": s["return_mean"],
        "hold_rms_deg_median": _median(pe["rms_deg"]),
        "push_peak_deg_median": _median(pe["peak_deg"]),
        "decay_median": _median(pe["decay"]),
        "contraction_median": _median(pe["contraction"]),
        "spearman_v_vs_steps_to_settle": spearman_v_vs_steps_to_settle(trunk["v"][:, :task_steps + 1],
                                                                       trunk["angle"][:, :task_steps + 1]),
        "violations": int(np.sum(pe["violations"])),
        "max_rise_max": _max(pe["max_rise"]),
        "v0_range": [float(np.min(trace["v"][:, 0])), float(np.max(trace["v"][:, 0]))],
        **({"sparsity": sparsity_value} if kind == "uniform" else {}),
        "per_episode": {"certified": certified.tolist(), "physical": phys.tolist(), "lyapunov": lyap.tolist(),
                        **{k: to_python(np.round(pe[k].astype(np.float64), 4))
                           for k in ("rms_deg", "offset_deg", "speed", "peak_deg", "decay", "contraction")},
                        "return": to_python(pe["return"].astype(np.float64))},
    }
    return row, (trace["v"], certified)


def _margins(args, policy_specs, reference_specs, has_plan, params, checkpoint, lyapunov, v_variables, kw, hold
             ) -> dict[str, dict]:
    """Every controller's disturbance margin (``verdict.margin``) on the ``margin`` stream, the dense policy's
    (``"policy"``) always: the physical part's reference."""
    verdict = kw["verdict"]
    keys = episode_keys(args.seed, "margin", verdict.margin_starts)
    kicks = margin_branch_kicks(verdict)
    specs = list(dict.fromkeys([("policy", None), *policy_specs]))
    population, perturbation, _ = _policy_population(specs, params, checkpoint, lyapunov)
    out = {}
    with tqdm(total=len(specs) + len(reference_specs) + int(has_plan), desc="margins", unit="controller",
              disable=args.no_progress) as bar:
        trace = verdict_traces(params, v_variables, keys, controller="policy", population=population,
                               perturbation=perturbation, margin=True, **kw)
        finite = _finite_params(population)
        for i, (kind, value) in enumerate(specs):
            out[controller_name(kind, value)] = margin(kicks, trace["branch_angle"][i], hold, bool(finite[i]))
        bar.update(len(specs))
        if reference_specs:
            for (kind, value), one in zip(reference_specs, _reference_traces(
                    reference_specs, params, v_variables, keys, progress=None, margin=True, **kw)):
                out[controller_name(kind, value)] = margin(kicks, one["branch_angle"], hold)
            bar.update(len(reference_specs))
        if has_plan:
            trace = verdict_traces(params, v_variables, keys, controller="plan", margin=True, **kw)
            out["plan"] = margin(kicks, trace["branch_angle"][0], hold)
            bar.update(1)
    return out


def run(args) -> dict:
    names = [controller_name(k, v) for k, v in args.controller]
    if len(set(names)) != len(names):
        raise ValueError(f"--controller lists a controller twice: {names}")
    checkpoint = cli.checkpoint_path(args)
    lyapunov = args.lyapunov if args.lyapunov is not None else lyapunov_path(checkpoint)
    env = cli.agent_env(args)
    check_steps(args.controller, from_preset(VerdictConfig, args.verdict), env.episode_length, args.verdict)
    cfg, params = load_agent(checkpoint)
    lyap_cfg, v_variables, metadata = load_lyapunov(lyapunov, ref_params=params)
    criteria = load_criteria(metadata)
    # each row is held to the dense loop of its kind: the planner to the planner's, the rest to the policy's
    physical = {kind: load_physical_criteria(metadata, kind)
                for kind in dict.fromkeys(["policy", *(_dense_of(k) for k, _ in args.controller)])}
    verdict = from_preset(VerdictConfig, args.verdict).replace(criterion=args.criterion)
    task_steps = env.episode_length
    if criteria.hold > verdict.branch_steps - verdict.contraction_window:
        raise ValueError(f"the V's criteria hold {criteria.hold} steps, more than a verdict branch leaves after "
                         f"its contraction window ({verdict.branch_steps} - {verdict.contraction_window})")
    policy_specs = [(k, v) for k, v in args.controller if k in POLICY_KINDS]
    reference_specs = [(k, v) for k, v in args.controller if k in REFERENCE_KINDS]
    has_plan = any(k in CONTROLLERS and controller_kind(k).plans for k, _ in args.controller)
    if policy_specs:
        population, perturbation, sparsities = _policy_population(policy_specs, params, checkpoint, lyapunov)
    out = cli.out_dir(args)
    t_start = time.perf_counter()
    keys = episode_keys(args.seed, EPISODE_STREAM, args.episodes)
    plan_keys = keys[: min(args.plan_episodes, args.episodes)]
    kw = dict(env=env, cfg=cfg, lyap_cfg=lyap_cfg, verdict=verdict)
    judge = dict(criteria=criteria, physical=physical["policy"], verdict=verdict, task_steps=task_steps)

    total = (len(policy_specs) + len(reference_specs)) * args.episodes + (plan_keys.shape[0] if has_plan else 0)
    margins = _margins(args, policy_specs, reference_specs, has_plan, params, checkpoint, lyapunov, v_variables, kw,
                       criteria.hold)
    judge["margins"] = margins
    rows, traces, states = {}, {}, []
    with tqdm(total=total, desc="episodes", unit="episode", disable=args.no_progress) as bar:
        if policy_specs:
            p = len(policy_specs)
            trace = verdict_traces(params, v_variables, keys, controller="policy", population=population,
                                   perturbation=perturbation, progress=lambda k: bar.update(p * k), **kw)
            finite = _finite_params(population)
            for i, (kind, value) in enumerate(policy_specs):
                one = {k: x[i] for k, x in trace.items()}
                name = controller_name(kind, value)
                rows[name], traces[name] = _row(name, kind, one, finite_params=bool(finite[i]),
                                                sparsity_value=sparsities[i], **judge)
                states.append(one)
        if reference_specs:
            for (kind, value), one in zip(reference_specs, _reference_traces(
                    reference_specs, params, v_variables, keys, progress=bar.update, **kw)):
                name = controller_name(kind, value)
                rows[name], traces[name] = _row(name, kind, one, finite_params=True, sparsity_value=0.0, **judge)
                states.append(one)
        if has_plan:
            trace = verdict_traces(params, v_variables, plan_keys, controller="plan", progress=bar.update, **kw)
            one = {k: x[0] for k, x in trace.items()}
            rows["plan"], traces["plan"] = _row("plan", "plan", one, finite_params=True, sparsity_value=0.0,
                                                **{**judge, "physical": physical["plan"]})
            states.append(one)
    ordered = [rows[n] for n in names]
    z_star, z_down = equilibrium_latents(env, params, cfg.model)
    v_hanging = float(lyapunov_value(lyap_cfg, v_variables, z_down))
    tightness = accepting_set_tightness(np.concatenate([s["v"].ravel() for s in states]),
                                        np.concatenate([s["angle"].ravel() for s in states]),
                                        np.concatenate([s["velocity"].ravel() for s in states]), criteria)
    must_fail = {part: int(sum(r[part]["k"] for r in ordered if r["must_fail"]))
                 for part in ("physical", "lyapunov", "certified")}
    result = {
        "checkpoint": cli.display_path(checkpoint),
        "lyapunov": cli.display_path(lyapunov),
        "seed": args.seed,
        "episode_stream": EPISODE_STREAM,
        "criteria": criteria.to_dict(),
        "physical_criteria": {k: c.to_dict() for k, c in physical.items()},
        "calibration": metadata.get("info", {}).get("calibration"),
        "verdict": verdict.to_dict(),
        "verdict_preset": args.verdict,
        "criterion": args.criterion,
        "episode_steps": verdict.steps(task_steps),
        "task_steps": task_steps,
        "trunk_steps": verdict.trunk_length(task_steps),
        "v_hanging": v_hanging,
        "v_equilibrium": float(lyapunov_value(lyap_cfg, v_variables, z_star)),
        "v_hanging_over_band": v_hanging / criteria.band,
        "accepting_set": tightness,
        "must_fail_certified": must_fail,
        "controllers": ordered,
        "wall_s": round(time.perf_counter() - t_start, 1),
    }
    atomic_write_json(out / "results.json", result)
    _plot(out / "v_traces.png", ordered, traces, criteria, task_steps)

    print(f"V's criteria: band {criteria.band:.3f}, rise_tol {criteria.rise_tol:.3f}, held level "
          f"{criteria.level:.4f}, hold {criteria.hold}; "
          f"V(hanging) {v_hanging:.1f} = {result['v_hanging_over_band']:.0f} x band")
    for kind, c in physical.items():
        print(f"physical criteria of {kind} (every row but plan is held to the policy's): hold RMS {c.rms_deg:.2f} "
              f"deg, offset {c.offset_deg:.2f} deg, max {c.max_deg:.2f} deg, speed {c.speed:.2f} rad/s, push excursion {c.peak_deg:.1f} deg, "
              f"decay {c.decay:.2f}")
    print(f"verdict episodes ({args.verdict}): {task_steps} task + {verdict.hold_steps} hold, then pushes of "
          f"+-{verdict.local_kick:g} and a kick of +-{verdict.kick:g} rad/s, {verdict.branch_steps} steps each; "
          f"certified = {args.criterion}; ! = must fail")
    print(f"{'controller':<22} {'episodes':>8} {'physical [95 % CI]':>22} {'lyapunov [95 % CI]':>22} "
          f"{'certified':>9} {'V rej phys':>10} {'margin':>7} {'return':>7}")
    for r in ordered:
        cells = []
        for part in ("physical", "lyapunov"):
            lo, hi = r[part]["interval"]
            cells.append(f"{r[part]['k']} [{lo:.2f}, {hi:.2f}]")
        print(f"{('! ' if r['must_fail'] else '  ') + r['name']:<22} {r['episodes']:>8} {cells[0]:>22} "
              f"{cells[1]:>22} {r['certified']['k']:>9} {r['v_rejects_physical']:>10} "
              f"{r['margin']['kick']:>6g}{'' if r['margin_kept'] else '!'} {r['return_mean']:>7.1f}")
    print(f"must-fail rows: certified episodes physical {must_fail['physical']}, lyapunov {must_fail['lyapunov']}, "
          f"{args.criterion} {must_fail['certified']} (want 0)")
    inside = tightness["inside_fraction"]
    print(f"accepting set: {tightness['accepted_states']} of {tightness['states']} states in the band, "
          f"{'-' if inside is None else f'{100 * inside:.2f} %'} of them within 12° and 1.5 rad/s of upright")
    print(f"wrote {cli.display_path(out / 'results.json')} and {cli.display_path(out / 'v_traces.png')}")
    return result


def main(argv: list[str] | None = None) -> dict:
    return cli.main(run, build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main() and 0)
