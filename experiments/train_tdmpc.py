"""Train TD-MPC from pixels on the MJX pendulum swing-up.

    python -m experiments.train_tdmpc --preset default --seed 0 --out runs/tdmpc_s0
    python -m experiments.train_tdmpc --out runs/tdmpc_s0 --seed 0 --resume --time-budget 540   # next chunk

Writes ``training_log.csv``, ``reward_curve.png``, ``results.json``, the agents ``agent/`` (latest evaluation) and
``agent_best/``, and the resumable ``checkpoints/`` into ``--out`` (see ``compact_jax.tdmpc.train``).

Training on a CPU, in chunks (no GPU needed; days rather than minutes). A round is one collected episode per env plus
the updates it pays for; ``--time-budget S`` stops before a round that would likely end after S seconds, with the
training checkpoint written, and ``--resume`` continues exactly where it stopped (a resumed run retraces the
uninterrupted one). On a 2-core CPU an update at batch 256 takes ~1 s of CPU (``benchmarks.update_speed``), so a round
of ``--num-envs 1`` (125 updates) takes ~2–3 min and 100k agent steps ~30–40 h. The first learning round runs all
updates owed for the seed steps at once (``--seed-steps 1000``: ~20 min), so give a chunk at least that much:

    python -m experiments.train_tdmpc --preset cpu --num-envs 1 --seed-steps 1000 --out runs/cpu --time-budget 3000
    python -m experiments.train_tdmpc --preset cpu --num-envs 1 --seed-steps 1000 --out runs/cpu --time-budget 3000 --resume

(the first starts the run; the second, with the same flags, continues it, chunk after chunk).

Keep each chunk's ``training_log.csv``, ``results.json`` and ``agent_best/``; the training checkpoint (14 MB of
networks and optimiser states, plus the replay buffer at 2.4 kB per agent step: 240 MB at 100k) only in its latest
copy. Measured on the shared 2-core CPU under load (about 10 jobs): a chunk of one round took 540 s (random
collection, 125 updates, compiling included) and the resumed one 730 s (light-planner collection, 125 updates).
"""

from __future__ import annotations

import argparse
import dataclasses

from compact_jax.envs import PendulumConfig, PendulumSwingup
from compact_jax.presets import from_preset, preset_names
from compact_jax.tdmpc.checkpoint import latest_training_checkpoint, read_training_metadata
from compact_jax.tdmpc.config import PlannerConfig, TDMPCConfig
from compact_jax.tdmpc.resume import resume_config
from compact_jax.tdmpc.train import train
from experiments import cli

# CLI flag -> TrainConfig field
_OVERRIDES = {
    "steps": "steps",
    "batch_size": "batch_size",
    "lr": "lr",
    "seed_steps": "seed_steps",
    "num_envs": "num_envs",
    "updates_per_step": "updates_per_step",
    "buffer_capacity": "buffer_capacity",
    "eval_every": "eval_every",
    "eval_episodes": "eval_episodes",
    "checkpoint_every": "checkpoint_every",
    "lr_decay_start": "lr_decay_start",
    "lr_decay_steps": "lr_decay_steps",
    "lr_final": "lr_final",
}


_learning_rate = cli.number(float, above=0, maximum=cli.LEARNING_RATE_MAX)


def build_parser() -> argparse.ArgumentParser:
    ap = cli.parser("python -m experiments.train_tdmpc", __doc__)
    ap.add_argument("--preset", choices=preset_names(TDMPCConfig), default=None,
                    help="config preset: default (TD-MPC), cpu (light collection planner), tiny (tests); "
                         "default: 'default', or the checkpoint's with --resume")
    cli.add_seed(ap, help="random seed")
    cli.add_out(ap, "training_log.csv, reward_curve.png, results.json, agent/, agent_best/, checkpoints/")
    ap.add_argument("--resume", action="store_true",
                    help="continue from the latest checkpoint in --out (same --seed; learning settings must match)")
    ap.add_argument("--steps", type=int, help="total agent steps to train (125 per episode)")
    ap.add_argument("--time-budget", type=cli.positive_float, default=None,
                    help="seconds: stop (checkpointed) before a round that would end later; continue with --resume")
    ap.add_argument("--num-envs", type=int, help="environments collected in parallel per round")
    ap.add_argument("--updates-per-step", type=cli.positive_float,
                    help="gradient updates per collected agent step (TD-MPC: 1)")
    ap.add_argument("--batch-size", type=int, help="replay batch size (TD-MPC pixels: 256)")
    ap.add_argument("--lr", type=_learning_rate,
                    help=f"Adam learning rate, in (0, {cli.LEARNING_RATE_MAX:g}] (TD-MPC pixels: 3e-4)")
    ap.add_argument("--lr-decay-start", type=cli.number(int, minimum=0),
                    help="agent step from which the learning rate decays linearly to --lr-final (default: constant "
                         "lr, as TD-MPC)")
    ap.add_argument("--lr-decay-steps", type=cli.number(int, minimum=1),
                    help="agent steps the decay lasts, >= 1 (default 10000; needs a decay: --lr-decay-start)")
    ap.add_argument("--lr-final", type=_learning_rate,
                    help=f"learning rate at the end of the decay, in (0, {cli.LEARNING_RATE_MAX:g}] (default 3e-5; "
                         "needs a decay: --lr-decay-start)")
    ap.add_argument("--seed-steps", type=int, help="agent steps of random actions before learning (TD-MPC: 5000)")
    ap.add_argument("--buffer-capacity", type=int, help="replay capacity in agent steps")
    ap.add_argument("--collect-planner", choices=("full", "light"), default=None,
                    help="planner for data collection: full (the agent's) or light (PlannerConfig.light(), for CPU)")
    ap.add_argument("--eval-every", type=int, help="evaluate every this many agent steps")
    ap.add_argument("--eval-episodes", type=int, help="episodes per evaluation (default 10)")
    ap.add_argument("--checkpoint-every", type=int, help="write a training checkpoint every this many agent steps")
    cli.add_integrator(ap, agent=False)
    cli.add_no_progress(ap)
    return ap


def config_from_args(args: argparse.Namespace, base: TDMPCConfig) -> TDMPCConfig:
    """``base`` with the flags that were given."""
    changes = {field: getattr(args, flag) for flag, field in _OVERRIDES.items() if getattr(args, flag) is not None}
    if args.collect_planner is not None:
        changes["collect_planner"] = PlannerConfig.light() if args.collect_planner == "light" else None
    return base.replace(train=dataclasses.replace(base.train, **changes))


def run(args) -> dict:
    integrator = args.integrator or "euler"
    if args.resume:
        latest = latest_training_checkpoint(f"{args.out}/checkpoints")
        if latest is None:
            raise FileNotFoundError(f"--resume: no training checkpoint in {args.out}/checkpoints")
        base, _, saved_integrator = read_training_metadata(latest)
        if args.preset is not None:  # the preset must be the checkpoint's (up to run-control fields)
            resume_config(config_from_args(args, from_preset(TDMPCConfig, args.preset)), base)
        integrator = args.integrator or saved_integrator  # a different --integrator is refused by the trainer
    else:
        base = from_preset(TDMPCConfig, args.preset or "default")
    cfg = config_from_args(args, base)
    decay_flags = [flag for flag in ("--lr-decay-steps", "--lr-final") if getattr(args, flag[2:].replace("-", "_"))
                   is not None]
    if decay_flags and cfg.train.lr_decay_start is None:
        raise ValueError(f"{', '.join(decay_flags)} only act with a learning-rate decay: give --lr-decay-start")
    results = train(cfg, args.out, seed=args.seed, resume=args.resume, time_budget=args.time_budget,
                    show_progress=not args.no_progress, env=PendulumSwingup(PendulumConfig(integrator=integrator)))

    def fmt(v):
        return "-" if v is None else f"{v:.1f}"

    print(f"\n{'agent steps':>12} {'episodes':>9} {'updates':>9} {'final eval':>16} {'best eval':>16} {'wall s':>8}")
    print(f"{results['env_steps']:>12} {results['episodes']:>9} {results['num_updates']:>9} "
          f"{fmt(results['final_eval_mean']) + ' ± ' + fmt(results['final_eval_std']):>16} "
          f"{fmt(results['best_eval_mean']) + ' @ ' + str(results['best_eval_step']):>16} {results['wall_time_s']:>8.0f}")
    if not results["complete"]:
        print(f"stopped at the time budget; continue with --resume --out {args.out} --seed {args.seed}")
    return results


main = cli.command(build_parser, run)


if __name__ == "__main__":
    main()
