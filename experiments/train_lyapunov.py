"""Train the neural Lyapunov function of a TD-MPC agent's dense closed loop and calibrate its stability verdict
(COM-PACT, Sec. "Performance Evaluation Function").

    python -m experiments.train_lyapunov --out runs/lyap [--checkpoint AGENT] [--seed 0]
    python -m experiments.lyapunov_validate --out runs/lyap_validate --lyapunov runs/lyap --seed 7 \
        --episodes 200 --controller policy plan uniform:0.06 drop:60 flip:40      # then check it on fresh seeds

1. collect: the dense loop (``--controller``, default the policy alone) runs ``--episodes`` episodes of
   ``--length`` agent steps (longer than the task's 125, so the cost to go is complete) from the task's random
   starts and from perturbed ones (a random angle and velocity, then a few steps of random torque); every
   observation is encoded by the agent's own (dense reference) encoder;
2. train: V learns the loop's cost to go on the true state (``compact_jax.lyapunov.data.SettleCost``: one per step
   outside 12° and 1.5 rad/s of upright, 0 in the balancing dead zone) with a Bellman term and a decrease hinge with
   a margin (``compact_jax.lyapunov.train``);
3. counterexamples: ``--rounds`` times, ``--cegis-episodes`` fresh episodes are collected, the steps where V fails
   to decrease by the margin get a larger weight, and V is retrained on all the data;
4. calibrate: on ``--calib-episodes`` other fresh verdict episodes of the dense loop (the task's 125 steps, a hold
   and a kick: ``compact_jax.lyapunov.verdict``), the band (the noise floor of V on a balancing pole, also measured
   on a pole held still across the dead zone) and the rise tolerance at the ``--calib-quantile`` of the episodes
   (``compact_jax.lyapunov.calibration``), stored with V, with the full verdict's false rejections on that split.
   ``--recalibrate`` does this step alone for the V already in ``--out``.

``--out`` becomes the V checkpoint (``metadata.json`` with the criteria, ``variables/``) and also receives
``results.json`` and ``lyapunov_training.png``. To ship V beside an agent, pass ``--out <checkpoint>/lyapunov``
(where the report, the search and the validation look for it). Deterministic for a given ``--seed``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import numpy as np
from tqdm.auto import tqdm

from compact_jax.io import atomic_savefig, atomic_write_json
from compact_jax.lyapunov.data import (DATA_CONTROLLERS, SettleCost, collect_latent_episodes, equilibrium_latents,
                                       pendulum_labels, training_starts)
from compact_jax.lyapunov.calibration import calibrate_verdict
from compact_jax.lyapunov.io import LYAPUNOV_FORMAT, load_lyapunov, save_lyapunov
from compact_jax.lyapunov.verdict import VerdictConfig
from compact_jax.presets import from_preset, preset_names
from compact_jax.streams import episode_keys, stream_key
from compact_jax.lyapunov.model import LyapunovConfig, lyapunov_value
from compact_jax.lyapunov.train import LyapunovTrainConfig, counterexample_rounds, fit_lyapunov
from compact_jax.tdmpc.checkpoint import load_agent
from experiments import cli

# key streams (``compact_jax.streams``): V's training starts, its initialisation, its counterexample rounds, the
# verdict's calibration episodes -- each its own, apart from the search's
_TRAIN, _INIT, _CEGIS, _CALIB = "v_training", "v_init", "v_counterexamples", "v_calibration"
COLLECT_BATCH = 128  # episodes per vmapped collection call


def build_parser() -> argparse.ArgumentParser:
    d, r = LyapunovTrainConfig.default(), LyapunovTrainConfig.retrain()
    p = cli.parser("python -m experiments.train_lyapunov", __doc__)
    cli.add_out(p, "the V checkpoint, results.json and the figure (e.g. <checkpoint>/lyapunov to ship it beside the "
                   "agent); an existing folder must be empty or hold a V checkpoint, which is replaced")
    cli.add_checkpoint(p, "agent checkpoint whose dense loop V certifies (default: the shipped agent)")
    cli.add_integrator(p, agent=True)
    cli.add_seed(p, help="PRNG seed of the starts, the rollouts and V's training")
    p.add_argument("--controller", choices=DATA_CONTROLLERS, default="policy",
                   help="the dense loop V is the cost to go of: the agent's policy alone (default; what the search "
                        "prunes), its MPPI planner (slow on CPU: lower --episodes), or the scripted swing-up")
    cli.add_positive(p, "--episodes", 768, "training episodes, half random starts at rest, half perturbed "
                                           "(default 768)", minimum=2)
    cli.add_positive(p, "--length", 200, "agent steps per collected episode, more than the task's 125 (default 200)")
    p.add_argument("--max-velocity", type=cli.non_negative_float, default=10.0,
                   help="perturbed starts: largest initial speed, rad/s (default 10)")
    cli.add_positive(p, "--rounds", 1, "counterexample rounds (default 1; 0 for none)", minimum=0)
    cli.add_positive(p, "--cegis-episodes", 256, "fresh episodes per counterexample round (default 256)")
    cli.add_positive(p, "--calib-episodes", 512,
                     "fresh verdict episodes of the dense loop on which the criteria are calibrated (default 512: at "
                     "the default quantile the band and the tolerance are the 2nd largest, not one outlier)")
    cli.add_positive(p, "--steps", d.steps, f"gradient updates of the first fit (default {d.steps})")
    cli.add_positive(p, "--retrain-steps", r.steps, f"gradient updates per counterexample round (default {r.steps})")
    cli.add_positive(p, "--batch-episodes", d.batch_episodes, f"episodes per update (default {d.batch_episodes})")
    p.add_argument("--boost", type=cli.non_negative_float, default=4.0,
                   help="extra decrease weight on a counterexample step (default 4)")
    p.add_argument("--calib-quantile", type=cli.fraction, default=0.995,
                   help="the band and the rise tolerance are this quantile of the dense calibration episodes' noise "
                        "floors and setbacks (default 0.995: each rejects about 0.5 %% of fresh dense episodes; 1: "
                        "the maximum, one outlier)")
    p.add_argument("--physical-quantile", type=cli.fraction, default=0.999,
                   help="the physical part's thresholds (the hold's RMS, offset and speed, a push's excursion and "
                        "decay) are this quantile of the dense calibration episodes (default 0.999: each rejects "
                        "about 0.1 %% of fresh dense episodes)")
    p.add_argument("--calib-controllers", nargs="+", choices=DATA_CONTROLLERS, default=None, metavar="CONTROLLER",
                   help="the dense loops whose verdict episodes calibrate the criteria together (each runs "
                        "--calib-episodes; default: --controller's alone). The shipped V is calibrated on policy and "
                        "plan: the verdict judges both, and the planner retries a failed swing-up (a setback of V) "
                        "more often than the policy (slow on CPU: a GPU call)")
    p.add_argument("--verdict", choices=preset_names(VerdictConfig), default="default",
                   help="the verdict episodes the criteria are calibrated on (VerdictConfig preset; default: default, "
                        "tiny: for tests)")
    p.add_argument("--recalibrate", action="store_true",
                   help="keep the V checkpoint in --out, only calibrate its criteria again (on the verdict episodes "
                        "of compact_jax.lyapunov.verdict)")
    cli.add_no_progress(p)
    return p


def _check_out(out: Path) -> None:
    """Refuse to replace a non-empty folder that is not a V checkpoint."""
    if out.is_dir() and any(out.iterdir()):
        meta = out / "metadata.json"
        if not (meta.is_file() and LYAPUNOV_FORMAT in meta.read_text(errors="replace")):
            raise ValueError(f"--out {out} is a non-empty folder that is not a Lyapunov checkpoint; "
                             "pick an empty or new folder")


def _collect(ref, starts, key, *, env, cfg, controller, length, bar) -> dict[str, np.ndarray]:
    parts = []
    n = starts["angle"].shape[0]
    for i in range(0, n, COLLECT_BATCH):
        chunk = jax.tree.map(lambda x: x[i:i + COLLECT_BATCH], starts)
        got = collect_latent_episodes(ref, ref, chunk, jax.random.fold_in(key, i), env=env, cfg=cfg,
                                      controller=controller, length=length)
        parts.append(jax.tree.map(np.asarray, got))
        bar.update(chunk["angle"].shape[0])
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def _plot(path: Path, log: list[dict], v_cal: np.ndarray, criteria) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_loss, ax_v) = plt.subplots(1, 2, figsize=(11, 4))
    steps = np.arange(1, len(log) + 1)
    for name in ("loss", "fit", "bellman", "decrease", "lower"):
        ax_loss.plot(steps, [max(r[name], 1e-8) for r in log], label=name)
    ax_loss.set(yscale="log", xlabel="chunk (all rounds)", title="V training loss")
    ax_loss.legend()
    for v in v_cal[:64]:
        ax_v.plot(np.maximum(v, 1e-3), lw=0.7, alpha=0.6)
    ax_v.axhline(criteria.band, color="k", ls="--", lw=0.8, label="band (noise floor)")
    ax_v.set(yscale="log", xlabel="agent step", ylabel="V (steps of cost to go)", title="V on calibration episodes")
    ax_v.legend()
    fig.tight_layout()
    atomic_savefig(fig, path)
    plt.close(fig)


def run(args) -> dict:
    if args.boost < 0 or not args.max_velocity >= 0:
        raise ValueError(f"need --boost >= 0 and --max-velocity >= 0, got {args.boost}, {args.max_velocity}")
    if not 0.5 <= args.calib_quantile <= 1.0:
        raise ValueError(f"--calib-quantile must be in [0.5, 1], got {args.calib_quantile}")
    out = Path(args.out)
    _check_out(out)
    if args.recalibrate:
        return recalibrate(args, out)
    checkpoint = cli.checkpoint_path(args)
    env = cli.agent_env(args)
    cfg, ref = load_agent(checkpoint)
    if not args.length > env.episode_length:
        raise ValueError(f"--length must exceed the task's {env.episode_length} steps, so the cost to go of the "
                         f"judged steps is complete; got {args.length}")
    tcfg = LyapunovTrainConfig.default().replace(steps=args.steps, batch_episodes=args.batch_episodes)
    rcfg = LyapunovTrainConfig.retrain().replace(steps=args.retrain_steps, batch_episodes=args.batch_episodes)
    lyap_cfg = LyapunovConfig.for_latent(cfg.model.latent_dim, knee=0.0)  # V = w: quadratic at z*, in units of J
    cost = SettleCost()
    stream = lambda s: stream_key(args.seed, s)  # noqa: E731
    kw = dict(env=env, cfg=cfg, controller=args.controller)
    z_star, z_down = equilibrium_latents(env, ref, cfg.model)
    t_start = time.perf_counter()
    total = args.episodes + args.rounds * args.cegis_episodes + args.calib_episodes * len(_calib_controllers(args))

    with tqdm(total=total, desc="collect", unit="episode", disable=args.no_progress) as bar:
        k_starts, k_roll = jax.random.split(stream(_TRAIN))
        starts = training_starts(k_starts, args.episodes, max_velocity=args.max_velocity)
        episodes = _collect(ref, starts, k_roll, length=args.length, bar=bar, **kw)
        data = pendulum_labels(episodes["z"], episodes["angle"], episodes["velocity"], cost)
        settled = np.asarray(data.decrease[:, 0])
        if not settled.any():
            raise ValueError(f"none of the {args.episodes} {args.controller} episodes settled upright, so there is "
                             "no closed loop to certify; is the agent trained? (try --controller plan)")
        bar.set_description("train V")
        variables, log = fit_lyapunov(data, z_star, stream(_INIT), lyap_cfg, tcfg, progress=False)

        def fresh(r):
            k_starts, k_roll = jax.random.split(jax.random.fold_in(stream(_CEGIS), r))
            got = _collect(ref, training_starts(k_starts, args.cegis_episodes, max_velocity=args.max_velocity),
                           k_roll, length=args.length, bar=bar, **kw)
            return pendulum_labels(got["z"], got["angle"], got["velocity"], cost)

        data, variables, more, rounds = counterexample_rounds(
            data, variables, z_star, stream(_INIT), lyap_cfg, tcfg, rcfg, fresh, args.rounds, args.boost,
            on_round=lambda r: bar.set_description(f"counterexamples {r + 1}"))
        log += more
        bar.set_description("calibrate")
        v_hanging = float(lyapunov_value(lyap_cfg, variables, z_down))
        criteria, physical, calibration, v_cal = _calibrate(args, env, cfg, ref, lyap_cfg, variables, v_hanging,
                                                            cost, bar)
    train_s = time.perf_counter() - t_start
    result = {
        "checkpoint": cli.display_path(checkpoint),
        "controller": args.controller,
        "seed": args.seed,
        "episodes": args.episodes,
        "length": args.length,
        "settled_episodes": int(settled.sum()),
        "counterexample_rounds": rounds,
        "train_s": round(train_s, 1),
        "lyapunov_config": lyap_cfg.to_dict(),
        "train_config": tcfg.to_dict(),
        "retrain_config": rcfg.to_dict(),
        "cost": cost.to_dict(),
        "criteria": criteria.to_dict(),
        "physical_criteria": {k: c.to_dict() for k, c in physical.items()},
        "calibration": calibration,
        "final_loss": log[-1],
        "v_equilibrium": float(lyapunov_value(lyap_cfg, variables, z_star)),
        "v_hanging": v_hanging,
    }
    info = {k: result[k] for k in ("checkpoint", "controller", "seed", "episodes", "length", "cost", "calibration")}
    cli.out_dir(args)
    save_lyapunov(out, lyap_cfg, variables, ref, criteria, info=info, physical=physical)
    atomic_write_json(out / "results.json", result)
    _plot(out / "lyapunov_training.png", log, v_cal, criteria)
    print(f"{'round':<6} {'fresh counterexample steps':>27}")
    for r in rounds:
        print(f"{r['round']:<6} {r['fresh_counterexample_steps']:>13} of {r['fresh_decrease_steps']}")
    _print_calibration(result, args, out, train_s)
    return result


def _calibrate(args, env, cfg, ref, lyap_cfg, variables, v_hanging, cost, bar):
    """The criteria at ``--calib-quantile`` on ``--calib-episodes`` verdict episodes of the dense loop (key stream
    ``_CALIB``), what was measured, and V of those episodes."""
    keys = calibration_keys(args.seed, args.calib_episodes)
    criteria, physical, calibration, traces = calibrate_verdict(
        ref, variables, keys, v_hanging, env=env, cfg=cfg, lyap_cfg=lyap_cfg,
        controllers=_calib_controllers(args),
        verdict=from_preset(VerdictConfig, args.verdict), quantile=args.calib_quantile, deadzone_deg=cost.angle_deadzone_deg,
        physical_quantile=args.physical_quantile, progress=bar.update)
    calibration.update({"seed": args.seed, "key_stream": _CALIB})
    return criteria, physical, calibration, traces["v"]


def calibration_keys(seed: int, episodes: int) -> jax.Array:
    """The verdict calibration's episode keys (stream ``v_calibration``)."""
    return episode_keys(seed, _CALIB, episodes)


def _calib_controllers(args) -> tuple[str, ...]:
    return tuple(dict.fromkeys(args.calib_controllers or [args.controller]))


def recalibrate(args, out: Path) -> dict:
    """``--recalibrate``: the V in ``--out`` keeps its weights; its criteria are calibrated again."""
    checkpoint = cli.checkpoint_path(args)
    env = cli.agent_env(args)
    cfg, ref = load_agent(checkpoint)
    lyap_cfg, variables, metadata = load_lyapunov(out, ref_params=ref)
    previous = metadata.get("info", {})
    if previous.get("controller", args.controller) != args.controller:
        raise ValueError(f"--recalibrate: this V is the cost to go of the {previous['controller']!r} loop; pass "
                         f"--controller {previous['controller']}")
    cost = SettleCost(**previous["cost"]) if isinstance(previous.get("cost"), dict) else SettleCost()
    _, z_down = equilibrium_latents(env, ref, cfg.model)
    v_hanging = float(lyapunov_value(lyap_cfg, variables, z_down))
    t_start = time.perf_counter()
    with tqdm(total=args.calib_episodes * len(_calib_controllers(args)), desc="calibrate", unit="episode", disable=args.no_progress) as bar:
        criteria, physical, calibration, _ = _calibrate(args, env, cfg, ref, lyap_cfg, variables, v_hanging, cost,
                                                        bar)
    results_path = out / "results.json"
    result = json.loads(results_path.read_text()) if results_path.is_file() else {}
    result.update({"checkpoint": cli.display_path(checkpoint), "criteria": criteria.to_dict(),
                   "physical_criteria": {k: c.to_dict() for k, c in physical.items()}, "calibration": calibration, "v_hanging": v_hanging,
                   "recalibrated_s": round(time.perf_counter() - t_start, 1)})
    info = {**previous, "calibration": calibration, "checkpoint": cli.display_path(checkpoint)}
    save_lyapunov(out, lyap_cfg, variables, ref, criteria, info=info, physical=physical)
    atomic_write_json(results_path, result)
    _print_calibration(result, args, out, result["recalibrated_s"])
    return result


def _print_calibration(result: dict, args, out: Path, wall_s: float) -> None:
    criteria, c = result["criteria"], result["calibration"]
    full = c["full_verdict"]
    print(f"V's criteria (quantile {c['quantile']}): band {criteria['band']:.3f} (noise floor), rise_tol "
          f"{criteria['rise_tol']:.3f}, held level {criteria['level']:.4f}, hold {criteria['hold']}; V(hanging) "
          f"{result['v_hanging']:.1f}")
    for name, phys in result["physical_criteria"].items():
        print(f"physical criteria of {name} (quantile {c['physical'][name]['quantile']}): hold RMS "
              f"{phys['rms_deg']:.2f} deg, offset {phys['offset_deg']:.2f} deg, max {phys['max_deg']:.2f} deg, speed {phys['speed']:.2f} rad/s, "
              f"push excursion {phys['peak_deg']:.1f} deg, decay {phys['decay']:.2f}")
    for name, row in [*c.get("by_controller", {}).items(), ("all", full)]:
        lo, hi = row["both"]["interval"]
        print(f"  {name}: physical {row['physical']['k']}/{row['physical']['n']}, lyapunov {row['lyapunov']['k']}, "
              f"both {row['both']['k']} [{lo:.3f}, {hi:.3f}], V rejects {row['v_rejects_physical']} physically "
              f"stable, return {row['return_mean']:.1f}")
    print(f"{wall_s:.0f} s; wrote V and results to {out}")
    print("check the verdict on fresh seeds: python -m experiments.lyapunov_validate --lyapunov", out, "--out DIR "
          "--seed S --controller policy plan unstable:1.003 unstable_retry:1.003 oscillate:1.5 bias:3 basin:3 spin "
          "hang late:40 drop:60 flip:40")


main = cli.command(build_parser, run)


if __name__ == "__main__":
    sys.exit(main() and 0)
