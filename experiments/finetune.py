"""Fine-tune a pruned agent by distilling the dense one into it (COM-PACT: post-pruning fine-tuning).

    python -m experiments.finetune --model runs/stability_boundary/pruned_model --out runs/finetune [--steps 1000]

``--model``: a pruned agent (``pruned_model/`` of ``experiments.stability_boundary`` / ``sparsity_target``: an agent
checkpoint with its pruning plan). The teacher is the dense agent it was cut from (recorded in the model; or
``--teacher``). ``compact_jax.search.finetune`` distils the teacher on the states the *pruned* controller visits
(DAgger): for ``--controller policy`` its actions (and latents), for ``plan`` every head the planner reads. The
pruned and the fine-tuned model are verified with the full verdict on the same fresh starts next to the dense one,
with the teacher's Lyapunov function and its calibrated criteria (``select.verify``: a sequential test of each part,
up to ``--max-verify-episodes``).

Writes into ``--out``: ``results.json`` (``finetune``: ``steps``, ``before`` and ``after`` verification, the loss
log; speed), ``finetune.png`` (loss and the verified return before / after), ``model/`` (the fine-tuned pruned
agent, loadable wherever an agent is) and ``checkpoint/`` (for ``--resume``; a resumed run equals an uninterrupted
one, and ``--resume`` with more ``--steps`` continues it).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np

from compact_jax.io import atomic_savefig, atomic_write_json
from compact_jax.pruning import expand
from compact_jax.search.compacted import load_pruned_agent, save_pruned_agent
from compact_jax.search.finetune import FinetuneCheckpoint, finetune
from compact_jax.search.problem import load_problem
from compact_jax.tdmpc.controller import CONTROLLERS
from compact_jax.lyapunov.verdict import VerdictConfig
from compact_jax.presets import from_preset, preset_names
from compact_jax.search.select import DenseRuns, verify
from compact_jax.tdmpc.checkpoint import read_agent_info
from experiments import cli

def build_parser():
    p = cli.parser("python -m experiments.finetune", __doc__)
    cli.add_out(p, "results.json, finetune.png, model/, checkpoint/")
    cli.add_seed(p, help="seed of the DAgger collections and the minibatches; the verification starts too")
    p.add_argument("--model", default=None, help="the pruned agent to fine-tune (a pruned_model/ folder; required)")
    cli.add_positive(p, "--steps", 1000, "distillation steps (>= 1; default 1000)")
    p.add_argument("--teacher", default=None,
                   help="the dense agent to distil (default: the one the model records it was cut from)")
    p.add_argument("--lyapunov", default=None, help="V for the verification (default: <teacher>/lyapunov)")
    p.add_argument("--controller", choices=CONTROLLERS, default="policy",
                   help="policy (default: distil the policy's actions) or plan (every head the planner reads)")
    cli.add_positive(p, "--max-verify-episodes", 200, "most fresh verdict episodes of the before / after sequential "
                                                      f"verification (default 200, at most {cli.VERIFY_EPISODES_MAX})",
                     maximum=cli.VERIFY_EPISODES_MAX)
    p.add_argument("--risk", type=cli.number(float, above=0, maximum=0.9), default=0.05,
                   help="the verification's stated risk (default 0.05, as the searches')")
    p.add_argument("--verdict", choices=preset_names(VerdictConfig), default="default",
                   help="the verdict episodes' phases (VerdictConfig preset; default: default, tiny: for tests)")
    p.add_argument("--resume", action="store_true", help="continue the fine-tuning checkpointed in OUT/checkpoint/")
    cli.add_finetune_args(p)
    cli.add_no_progress(p)
    return p


def teacher_path(model: Path, teacher: str | None) -> Path:
    """``--teacher``, else the dense agent the pruned model records (``ValueError`` if it is gone)."""
    if teacher is not None:
        return Path(teacher)
    source = read_agent_info(model).get("pruning", {}).get("source_checkpoint")
    if source is None or not Path(source).exists():
        raise ValueError(f"the pruned model {cli.display_path(model)} records no dense agent that exists here "
                         f"({source!r}); pass --teacher")
    return Path(source)


def load_model(args, purpose: str):
    """``--model`` (required) and ``--teacher``: ``(model, small_cfg, small, plan, teacher)`` — the pruned agent
    ``purpose`` says what is done to, and the dense agent it was cut from (``teacher_path``)."""
    if args.model is None:
        raise ValueError(f"--model is required: the pruned agent to {purpose} (a pruned_model/ folder)")
    model = Path(args.model)
    if not model.exists():
        raise FileNotFoundError(f"--model {cli.display_path(model)}: no pruned agent there")
    small_cfg, small, plan = load_pruned_agent(model)
    return model, small_cfg, small, plan, teacher_path(model, args.teacher)


def plot(path: Path, log: dict, before: dict, after: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_l, ax_r) = plt.subplots(1, 2, figsize=(11, 4))
    steps = [r["step"] for r in log["rows"]]
    for name in [k for k in log["rows"][0] if k not in ("step", "wall_s")]:
        ax_l.semilogy(steps, [r[name] for r in log["rows"]], label=name)
    ax_l.set(xlabel="distillation step", ylabel="loss (mean over the chunk)", title="distillation")
    ax_l.legend()
    labels = ["dense", "pruned", "fine-tuned"]
    values = [before["dense"]["return_mean"], before["pruned"]["return_mean"], after["pruned"]["return_mean"]]
    ax_r.bar(labels, values, color=["tab:blue", "tab:orange", "tab:green"])
    ax_r.set(ylabel="mean return (verification episodes)", title="before / after fine-tuning")
    fig.tight_layout()
    atomic_savefig(fig, path)
    plt.close(fig)


def run(args) -> dict:
    t_start = time.perf_counter()
    model, small_cfg, small, plan, teacher = load_model(args, "fine-tune")
    config = cli.finetune_config(args, args.steps)
    problem = load_problem(teacher, args.lyapunov, args.controller)
    if problem.groups.leaf_paths != plan.groups.leaf_paths or problem.groups.leaf_shapes != plan.groups.leaf_shapes:
        raise ValueError(f"the pruned model {cli.display_path(model)} was not cut from {cli.display_path(teacher)}")
    if args.resume and not (Path(args.out) / "checkpoint" / "metadata.json").is_file():
        raise FileNotFoundError(f"--resume: no fine-tuning checkpoint in {cli.display_path(Path(args.out) / 'checkpoint')}")
    out = cli.out_dir(args)
    c = np.asarray(plan.coefficients, np.float32)
    settings = {"finetune": {k: v for k, v in dataclasses.asdict(config).items() if k != "steps"}, "seed": args.seed,
                "controller": args.controller, "model": cli.display_path(model), "teacher": cli.display_path(teacher)}
    ckpt = FinetuneCheckpoint(out / "checkpoint", small_cfg, problem.setup.env.config.integrator, settings)
    if not args.resume and ckpt.exists():
        raise ValueError(f"{cli.display_path(out / 'checkpoint')} holds a fine-tuning run; pass --resume or another --out")
    verdict = from_preset(VerdictConfig, args.verdict).replace(risk=args.risk, max_episodes=args.max_verify_episodes)
    try:
        verdict.sequential()
    except ValueError as e:
        raise ValueError(f"--max-verify-episodes {args.max_verify_episodes} cannot show risk {args.risk}: {e}") from None
    dense = DenseRuns()
    before = verify(problem, c, args.seed, verdict, controller=expand(plan.groups, small, c), dense=dense)
    tuned, log = finetune(small_cfg, small, problem.cfg, problem.params, problem.setup.env, config,
                          controller=args.controller, seed=args.seed, checkpoint=ckpt, resume=args.resume,
                          progress=not args.no_progress)
    after = verify(problem, c, args.seed, verdict, controller=expand(plan.groups, tuned, c), dense=dense)
    model_dir = save_pruned_agent(out / "model", small_cfg, tuned, plan, integrator=problem.setup.env.config.integrator,
                                  source=cli.display_path(teacher),
                                  info={"finetune": {"steps": config.steps, "from": cli.display_path(model)}})
    steps_per_s = config.steps / log["wall_s"] if log["wall_s"] > 0 else None
    result = {
        "experiment": "finetune",
        "seed": args.seed,
        "controller": args.controller,
        "model": cli.display_path(model),
        "teacher": cli.display_path(teacher),
        "finetune": {"steps": config.steps, "config": dataclasses.asdict(config), "before": before.to_dict(),
                     "after": after.to_dict(), "log": log["rows"], "wall_s": log["wall_s"], "steps_per_s": steps_per_s},
        "return_mean": after.pruned["return_mean"],
        "dense_return_mean": after.dense["return_mean"],
        "stable": after.stable,
        "fine_tuned_model": cli.display_path(model_dir),
        "wall_s": round(time.perf_counter() - t_start, 1),
    }
    atomic_write_json(out / "results.json", result)
    plot(out / "finetune.png", log, result["finetune"]["before"], result["finetune"]["after"])
    print(f"{'controller':<11} {'episodes':>8} {'return':>7} {'physical':>9} {'lyapunov':>9}   (fresh verdict "
          "episodes of the verification stream)")
    for name, m in (("dense", after.dense), ("pruned", before.pruned), ("fine-tuned", after.pruned)):
        print(f"{name:<11} {m['episodes']:>8} {m['return_mean']:>7.1f} {m['physical']['rate']:>9.2f} "
              f"{m['lyapunov']['rate']:>9.2f}")
    print(f"before: {before.verdict_line()}")
    print(f"after:  {after.verdict_line()}")
    print(f"{config.steps} steps, {log['wall_s']:.0f} s of fine-tuning; wrote {cli.display_path(out / 'results.json')}")
    return result


main = cli.command(build_parser, run)


if __name__ == "__main__":
    main()
