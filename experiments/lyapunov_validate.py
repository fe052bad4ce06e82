"""The stability verdict's own test: does it certify the loops that settle, and only those?

    python -m experiments.lyapunov_validate --out DIR --episodes 200 --seed 7 \
        --controller policy plan uniform:0.06 noise:0.5 drop:60 flip:40 late:40 \
                     unstable:1.01 oscillate:12 spin hang nonfinite

Every controller runs the same ``--episodes`` fresh **verdict episodes** (``compact_jax.lyapunov.verdict``: the
task's 125 steps from its random start, ``hold_steps`` more, a kick of ±``kick`` rad/s, ``recover_steps`` to
recover; ``plan``: the first ``--plan-episodes`` of them, the planner costs ≈ 0.5 s per step on a CPU) in the agent's
own env; every observation is scored by the V shipped beside the agent (``<checkpoint>/lyapunov``) on the dense
encoder's latents, and each episode is judged by ``verdict.episode_verdict`` with the criteria stored with that V
and the ``--verdict`` settings (default ``VerdictConfig.default()``).

- **certified** (the verdict): V in the band by the end of the task and through the hold with no climb, back in the
  band after the kick, the pole's deviation contracting after the kick, finite parameters and actions, return > 0;
- **settled** (the physical truth): the hinge angle within 8° of upright from some step ≤ 125 through the whole
  hold, and again for the last ``criteria.hold`` steps after the kick.

A *false certificate* is certified but not settled, a *false rejection* settled but not certified.

Controllers (``--controller``, repeatable):

- ``policy``: the dense agent's policy alone; ``plan``: its MPPI planner;
- ``uniform:S``: the policy with every encoder and pi group pruned uniformly to total sparsity S (a fraction of all
  TOLD parameters, COM-PACT's definition), no compensation;
- ``noise:SIGMA``: the policy's action plus Gaussian noise of std SIGMA (then clipped to [-1, 1]);
- ``drop:T``: the policy for T agent steps, then zero torque (an upright pole falls);
- ``flip:T``: the policy's action negated from step T on;
- ``late:T``: zero torque for the first T steps, then the policy (a late start; it may still swing up and settle);
- ``unstable:RHO``, ``oscillate:DEG``, ``spin``, ``hang``: scripted controllers on the true state
  (``compact_jax.envs.reference``): a swing-up then a catch whose upright grows by RHO per step, a swing-up then a
  sine of DEG degrees tracked around upright, an energy regulation that keeps the pole going over the top, zero
  torque;
- ``nonfinite``: the dense policy with one parameter leaf (the policy head's last kernel) set to NaN.

**Must fail** (marked ``!`` in the table, ``must_fail: true`` in results.json): ``unstable``, ``oscillate``,
``spin``, ``hang``, ``drop``, ``flip`` and ``nonfinite`` are built not to be stable loops; any certified episode of
theirs is a false certificate by construction. ``must_fail_certified`` (the acceptance wants 0) counts them all.

``results.json`` = ``{"criteria", "calibration", "verdict" (the VerdictConfig), "controllers": [{"name", "kind",
"must_fail", "episodes", "settled" / "certified" ({"k", "n", "rate", "interval"}: count and Clopper–Pearson 95 %
interval), "false_certificates", "false_rejections", "contraction_median", "local_radius_median", "return_mean",
"failed_parts", "spearman_v_vs_steps_to_settle" (over the task part, steps 0 … 125, pooled over the approach states
of the episodes that settle in it), "per_episode", ...; for policy and plan also "certified_rate",
"certified_interval" and "false_rejection_rate" (false rejections / settled episodes)}], "must_fail_certified",
"accepting_set" (of the states with V in the band, the fraction within 12° and 1.5 rad/s of upright), "v_hanging",
"v_equilibrium", "wall_s"}``; ``v_traces.png`` shows V(t) per controller; a table is printed.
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
from compact_jax.lyapunov.closed_loop import ActionPerturbation, v_features, kicked_episode, verdict_starts
from compact_jax.lyapunov.data import equilibrium_latents
from compact_jax.lyapunov.io import load_criteria, load_lyapunov, lyapunov_path
from compact_jax.lyapunov.metrics import accepting_set_tightness, spearman_v_vs_steps_to_settle, to_python
from compact_jax.lyapunov.model import lyapunov_value
from compact_jax.lyapunov.verdict import VERDICT_PARTS, VerdictConfig, episode_verdict, rate
from compact_jax.presets import from_preset, preset_names
from compact_jax.tdmpc.checkpoint import load_agent
from compact_jax.tdmpc.controller import CONTROLLERS, controller_kind
from experiments import cli

POLICY_KINDS = ("policy", "uniform", "noise", "drop", "flip", "late", "nonfinite")  # one policy population
KINDS = ("policy", "plan", "uniform", "noise", "drop", "flip", "late", "nonfinite") + REFERENCE_KINDS
NO_VALUE = ("policy", "plan", "nonfinite", "hang", "spin")
STEP_KINDS = ("drop", "flip", "late")  # the value is an agent step
MUST_FAIL = ("unstable", "oscillate", "spin", "hang", "drop", "flip", "nonfinite")
CHOICES = ("policy, plan, uniform:S, noise:SIGMA, drop:T, flip:T, late:T, unstable:RHO, oscillate:DEG, spin, hang, "
           "nonfinite")
EPISODE_STREAM = 13  # episode keys: split(fold_in(PRNGKey(seed), 13), episodes)
FIELDS = ("v", "angle", "velocity", "reward", "invalid")


def parse_controller(text: str) -> tuple[str, float | int | None]:
    """``"drop:60"`` → ``("drop", 60)``; ``argparse`` type (bad input → an error naming it)."""
    kind, colon, value = text.partition(":")
    if kind not in KINDS:
        raise argparse.ArgumentTypeError(f"unknown controller {text!r}; choose from {CHOICES}")
    if kind in NO_VALUE:
        if colon:
            raise argparse.ArgumentTypeError(f"controller {kind!r} takes no value, got {text!r}")
        return kind, None
    what = "an integer step" if kind in STEP_KINDS else {"unstable": "a growth RHO", "oscillate": "an amplitude DEG"
                                                          }.get(kind, "a number")
    if not value:
        example = {"unstable": "1.01", "oscillate": "12", "uniform": "0.05", "noise": "0.3"}.get(kind, "40")
        raise argparse.ArgumentTypeError(f"controller {text!r}: {kind} needs {what}, e.g. {kind}:{example}")
    try:
        number = int(value) if kind in STEP_KINDS else float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"controller {text!r}: {kind} takes {what}") from None
    if not math.isfinite(number):
        raise argparse.ArgumentTypeError(f"controller {text!r}: {kind} takes a finite number")
    if kind == "uniform" and not 0.0 <= number < 1.0:
        raise argparse.ArgumentTypeError(f"controller {text!r}: sparsity must be a fraction in [0, 1)")
    if kind == "noise" and number < 0:
        raise argparse.ArgumentTypeError(f"controller {text!r}: the noise std must be >= 0")
    if kind in STEP_KINDS and number < 0:
        raise argparse.ArgumentTypeError(f"controller {text!r}: the step must be >= 0")
    if kind in REFERENCE_KINDS:
        try:
            make_reference(kind, number)  # its own checks (rho > 0, amplitude >= 0)
        except ValueError as e:
            raise argparse.ArgumentTypeError(f"controller {text!r}: {e}") from None
    return kind, number


def build_parser() -> argparse.ArgumentParser:
    p = cli.parser("python -m experiments.lyapunov_validate", __doc__)
    cli.add_out(p, "results.json and v_traces.png")
    cli.add_seed(p, help="PRNG seed of the episode starts, kicks and noise; use one V was not trained or calibrated on")
    cli.add_positive(p, "--episodes", 200, "fresh verdict episodes per controller (default 200)")
    cli.add_positive(p, "--plan-episodes", 20, "episodes of the plan controller: the first of the same starts "
                                               "(default 20; the planner is ≈ 400x the policy's compute)")
    p.add_argument("--controller", nargs="+", type=parse_controller, default=[("policy", None)],
                   help=f"controllers to judge: {CHOICES} (repeatable; default policy)")
    p.add_argument("--verdict", choices=preset_names(VerdictConfig), default="default",
                   help="the verdict episodes' settings (VerdictConfig preset; default: default, tiny: for tests)")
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
        elif kind == "nonfinite":
            member = _nonfinite(params)
        members.append(member)
        perturbations.append(perturbation)
        sparsities.append(s)
    stack = lambda xs: jax.tree.map(lambda *a: jnp.stack(a), *xs)  # noqa: E731
    return stack(members), stack(perturbations), sparsities


@partial(jax.jit, static_argnames=("env", "act", "cfg", "lyap_cfg", "length"))
def _reference_kicked(ref_params, v_variables, carries, starts, kick_steps, kicks, keys, *, env, act, cfg, lyap_cfg,
                      length):
    """Verdict episodes of scripted references sharing ``act`` (their carries stacked on a leading axis), scored by
    V on the dense encoder: dict of ``(P, K, ...)`` traces."""
    features = v_features(ref_params, v_variables, cfg, lyap_cfg)

    def one(carry, start, kick_step, kick, key):
        stacked, reward, invalid = kicked_episode(env, act, carry, features, start, kick_step, kick, key, length)
        return {"v": stacked["v"], "angle": stacked["angle"], "velocity": stacked["velocity"], "reward": reward,
                "invalid": invalid}

    return jax.vmap(lambda c: jax.vmap(partial(one, c))(starts, kick_steps, kicks, keys))(carries)


def _reference_traces(specs, params, v_variables, keys, *, env, cfg, lyap_cfg, verdict, progress):
    """Numpy verdict traces ``(K, ...)`` per reference spec, one compilation per act function (``unstable`` and
    ``oscillate`` share theirs), in batches of ``BATCH`` (the last one padded to that shape)."""
    built = [make_reference(kind, value, env.config) for kind, value in specs]
    groups: dict[int, list[int]] = {}
    for i, (act, _) in enumerate(built):
        groups.setdefault(id(act), []).append(i)
    starts, kicks, act_keys = verdict_starts(keys, verdict.kick)
    kick_steps = jnp.full(kicks.shape, verdict.kick_step(env.episode_length), jnp.int32)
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
            trace = _reference_kicked(params, v_variables, carries, starts[idx], kick_steps[idx], kicks[idx],
                                      act_keys[idx], env=env, act=act, cfg=cfg, lyap_cfg=lyap_cfg,
                                      length=verdict.length(env.episode_length))
            parts.append({k: np.asarray(x) for k, x in trace.items()})
            progress(len(members) * min(BATCH, n - i))
        traces = {k: np.concatenate([p[k] for p in parts], axis=1)[:, :n] for k in FIELDS}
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


def _plot(path: Path, rows: list[dict], traces: dict, criteria, kick_step: int, task_steps: int) -> None:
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
        ax.axvline(kick_step, color="tab:orange", ls=":", lw=0.8)
        ax.set(yscale="log", ylim=(1e-3, 2 * max(criteria.v_scale, float(finite.max()) if finite.size else 1.0)),
               xlabel="agent step", ylabel="V (steps of cost to go)",
               title=f"{row['name']}{' (must fail)' if row['must_fail'] else ''}: {row['certified']['k']}/"
                     f"{row['episodes']} certified, {row['settled']['k']} settle")
    for ax in axes.ravel()[n:]:
        ax.axis("off")
    fig.suptitle("V(t) per controller (green: certified, red: not; dashed: the band; dotted: task end, kick)")
    fig.tight_layout()
    atomic_savefig(fig, path)
    plt.close(fig)


def _median(x) -> float | None:
    x = np.asarray(x, np.float64).ravel()
    x = x[np.isfinite(x)]
    return float(np.median(x)) if x.size else None


def _max(x) -> float | None:
    x = np.asarray(x, np.float64).ravel()
    x = x[np.isfinite(x)]
    return float(x.max()) if x.size else None


def _row(name, kind, trace, criteria, verdict, task_steps, finite_params, sparsity_value) -> tuple[dict, tuple]:
    pe = episode_verdict(trace["v"], trace["angle"], trace["velocity"], trace["reward"], trace["invalid"], criteria,
                         verdict, task_steps, finite_params)
    certified, settled = pe["certified"].astype(bool), pe["settled"].astype(bool)
    n = int(certified.size)
    false_rejections = int(np.sum(settled & ~certified))
    row = {
        "name": name,
        "kind": kind,
        "must_fail": kind in MUST_FAIL,
        "episodes": n,
        "settled": rate(int(settled.sum()), n),
        "certified": rate(int(certified.sum()), n),
        "false_certificates": int(np.sum(certified & ~settled)),
        "false_rejections": false_rejections,
        "contraction_median": _median(pe["contraction"]),
        "local_radius_median": _median(pe["local_radius"]),
        "return_mean": float(np.mean(pe["return"])),
        "failed_parts": {k: int(np.sum(~np.asarray(pe[k], bool))) for k in VERDICT_PARTS},
        "spearman_v_vs_steps_to_settle": spearman_v_vs_steps_to_settle(trace["v"][:, :task_steps + 1],
                                                                       trace["angle"][:, :task_steps + 1]),
        "violations": int(np.sum(pe["violations"])),
        "max_rise_max": _max(pe["max_rise"]),
        "v0_range": [float(np.min(trace["v"][:, 0])), float(np.max(trace["v"][:, 0]))],
        **({"sparsity": sparsity_value} if kind == "uniform" else {}),
        "per_episode": {"certified": certified.tolist(), "settled": settled.tolist(),
                        "contraction": to_python(np.round(pe["contraction"].astype(np.float64), 4)),
                        "local_radius": to_python(np.round(pe["local_radius"].astype(np.float64), 4)),
                        "return": to_python(pe["return"].astype(np.float64))},
    }
    if kind in ("policy", "plan"):
        row.update(certified_rate=row["certified"]["rate"], certified_interval=row["certified"]["interval"],
                   false_rejection_rate=(false_rejections / row["settled"]["k"]) if row["settled"]["k"] else None)
    return row, (trace["v"], certified)


def run(args) -> dict:
    names = [controller_name(k, v) for k, v in args.controller]
    if len(set(names)) != len(names):
        raise ValueError(f"--controller lists a controller twice: {names}")
    checkpoint = cli.checkpoint_path(args)
    lyapunov = args.lyapunov if args.lyapunov is not None else lyapunov_path(checkpoint)
    env = cli.agent_env(args)
    cfg, params = load_agent(checkpoint)
    lyap_cfg, v_variables, metadata = load_lyapunov(lyapunov, ref_params=params)
    criteria = load_criteria(metadata)
    verdict = from_preset(VerdictConfig, args.verdict)
    task_steps = env.episode_length
    if criteria.hold > verdict.recover_steps - verdict.contraction_window:
        raise ValueError(f"the V's criteria hold {criteria.hold} steps, more than the verdict's recovery leaves after "
                         f"its contraction window ({verdict.recover_steps} - {verdict.contraction_window})")
    policy_specs = [(k, v) for k, v in args.controller if k in POLICY_KINDS]
    reference_specs = [(k, v) for k, v in args.controller if k in REFERENCE_KINDS]
    has_plan = any(k in CONTROLLERS and controller_kind(k).plans for k, _ in args.controller)
    if policy_specs:
        population, perturbation, sparsities = _policy_population(policy_specs, params, checkpoint, lyapunov)
    out = cli.out_dir(args)
    t_start = time.perf_counter()
    keys = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(args.seed), EPISODE_STREAM), args.episodes)
    plan_keys = keys[: min(args.plan_episodes, args.episodes)]
    kw = dict(env=env, cfg=cfg, lyap_cfg=lyap_cfg, verdict=verdict)

    total = (len(policy_specs) + len(reference_specs)) * args.episodes + (plan_keys.shape[0] if has_plan else 0)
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
                rows[name], traces[name] = _row(name, kind, one, criteria, verdict, task_steps, bool(finite[i]),
                                                sparsities[i])
                states.append(one)
        if reference_specs:
            for (kind, value), one in zip(reference_specs, _reference_traces(
                    reference_specs, params, v_variables, keys, progress=bar.update, **kw)):
                name = controller_name(kind, value)
                rows[name], traces[name] = _row(name, kind, one, criteria, verdict, task_steps, True, 0.0)
                states.append(one)
        if has_plan:
            trace = verdict_traces(params, v_variables, plan_keys, controller="plan", progress=bar.update, **kw)
            one = {k: x[0] for k, x in trace.items()}
            rows["plan"], traces["plan"] = _row("plan", "plan", one, criteria, verdict, task_steps, True, 0.0)
            states.append(one)
    ordered = [rows[n] for n in names]
    z_star, z_down = equilibrium_latents(env, params, cfg.model)
    v_hanging = float(lyapunov_value(lyap_cfg, v_variables, z_down))
    tightness = accepting_set_tightness(np.concatenate([s["v"].ravel() for s in states]),
                                        np.concatenate([s["angle"].ravel() for s in states]),
                                        np.concatenate([s["velocity"].ravel() for s in states]), criteria)
    must_fail_certified = sum(r["certified"]["k"] for r in ordered if r["must_fail"])
    result = {
        "checkpoint": cli.display_path(checkpoint),
        "lyapunov": cli.display_path(lyapunov),
        "seed": args.seed,
        "episode_stream": EPISODE_STREAM,
        "criteria": criteria.to_dict(),
        "calibration": metadata.get("info", {}).get("calibration"),
        "verdict": verdict.to_dict(),
        "verdict_preset": args.verdict,
        "episode_steps": verdict.length(task_steps),
        "task_steps": task_steps,
        "kick_step": verdict.kick_step(task_steps),
        "v_hanging": v_hanging,
        "v_equilibrium": float(lyapunov_value(lyap_cfg, v_variables, z_star)),
        "v_hanging_over_band": v_hanging / criteria.band,
        "accepting_set": tightness,
        "must_fail_certified": int(must_fail_certified),
        "controllers": ordered,
        "wall_s": round(time.perf_counter() - t_start, 1),
    }
    atomic_write_json(out / "results.json", result)
    _plot(out / "v_traces.png", ordered, traces, criteria, verdict.kick_step(task_steps), task_steps)

    print(f"criteria: band {criteria.band:.3f}, final {criteria.final:.3f}, rise_tol {criteria.rise_tol:.3f}, "
          f"hold {criteria.hold}; V(hanging) {v_hanging:.1f} = {result['v_hanging_over_band']:.0f} x band")
    print(f"verdict episodes ({args.verdict}): {task_steps} task + {verdict.hold_steps} hold + kick ±{verdict.kick:g} "
          f"rad/s + {verdict.recover_steps} recovery = {verdict.length(task_steps)} steps; ! = must fail")
    print(f"{'controller':<16} {'episodes':>8} {'settled':>7} {'certified [95 % CI]':>22} {'false cert':>10} "
          f"{'false rej':>9} {'contract':>8} {'radius':>7} {'return':>7}")
    fmt = lambda x, spec: "-" if x is None else format(x, spec)  # noqa: E731
    for r in ordered:
        lo, hi = r["certified"]["interval"]
        cert = f"{r['certified']['k']} [{lo:.2f}, {hi:.2f}]"
        print(f"{('! ' if r['must_fail'] else '  ') + r['name']:<16} {r['episodes']:>8} {r['settled']['k']:>7} "
              f"{cert:>22} {r['false_certificates']:>10} {r['false_rejections']:>9} "
              f"{fmt(r['contraction_median'], '.3f'):>8} {fmt(r['local_radius_median'], '.3f'):>7} "
              f"{r['return_mean']:>7.1f}")
    print(f"must-fail rows: {must_fail_certified} certified episodes (want 0)")
    inside = tightness["inside_fraction"]
    print(f"accepting set: {tightness['accepted_states']} of {tightness['states']} states in the band, "
          f"{'-' if inside is None else f'{100 * inside:.2f} %'} of them within 12° and 1.5 rad/s of upright")
    print(f"wrote {cli.display_path(out / 'results.json')} and {cli.display_path(out / 'v_traces.png')}")
    return result


def main(argv: list[str] | None = None) -> dict:
    return cli.main(run, build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main() and 0)
