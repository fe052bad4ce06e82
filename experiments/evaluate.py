"""Evaluate a controller on the pixel pendulum swing-up.

    python -m experiments.evaluate --controller scripted --episodes 20 --seed 0 --out runs/eval_scripted [--gif]
    python -m experiments.evaluate --controller plan --episodes 10 --seed 0 --out runs/eval_plan [--checkpoint DIR]
    python -m experiments.evaluate --controller policy --episodes 10 --seed 0 --out runs/eval_policy
    python -m experiments.evaluate --controller policy --backend dm_control --episodes 10 --seed 0 --out runs/eval_dmc

Controllers: ``scripted`` (energy pumping + LQR on the true state), ``plan`` (the TD-MPC agent's MPPI planner with
its full settings, no exploration noise) and ``policy`` (the agent's policy network alone). The agent is the
package's shipped checkpoint unless ``--checkpoint`` names another — any agent checkpoint, a pruned model
(``OUT/pruned_model`` of a coefficient search) included — and runs in the env it was trained on; the scripted
controller runs in the ``--integrator`` env (default euler). Episode i starts from ``split(PRNGKey(seed))[i]`` for
every controller, so controllers compared at one seed face the same start states.

``--backend dm_control`` runs the episodes in dm_control's own pendulum (``suite.load("pendulum", "swingup")``,
``compact_jax.envs.dmc``) instead of our MJX env: dm_control's physics, reward and episode end, from the same starts
and with the same random keys as the MJX run at that seed; the agent's pixels are still rendered by our renderer, from
dm_control's state. dm_control integrates with Euler, so an agent trained on RK4 runs there in dynamics it was not
trained on (``agent_integrator`` in results.json says which it was). It steps on the host: one episode at a time.

Writes ``OUT/results.json`` (controller, backend, integrator, episodes, seed, return_mean, return_std, returns,
total_params, checkpoint, agent_integrator; ``mean_reward``, ``std_reward`` and ``rewards`` repeat them under their
old names for one release) and, with ``--gif``, ``OUT/episode.gif``: the first episode as the agent sees it (newest RGB frame, upscaled).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax
import numpy as np

from tqdm.auto import tqdm

from compact_jax.envs import PendulumSwingup
from compact_jax.envs import dmc
from compact_jax.envs.rollout import episode, feedback, host_episode
from compact_jax.envs.scripted import ScriptedController
from compact_jax.io import atomic_write_bytes, atomic_write_json
from compact_jax.tdmpc.checkpoint import load_agent
from compact_jax.tdmpc.model import count_params
from compact_jax.tdmpc.controller import CONTROLLERS
from compact_jax.tdmpc.rollout import agent_controller, agent_episodes
from experiments import cli

EVALUATED = ("scripted", *CONTROLLERS)  # the scripted baseline beside the agent's kinds
BACKENDS = ("mjx", "dm_control")


def _observe_frames(state, action):
    return {"reward": state.reward, "frame": state.obs[..., -3:]}


def evaluate_scripted(env: PendulumSwingup, episodes: int, seed: int, want_gif: bool):
    ctrl = feedback(ScriptedController(env.config))
    keys = jax.random.split(jax.random.PRNGKey(seed), episodes)
    returns = jax.jit(jax.vmap(lambda k: episode(env, ctrl, None, k)[0]))(keys)
    frames = None
    if want_gif:
        _, trace = jax.jit(lambda k: episode(env, ctrl, None, k, observe=_observe_frames))(keys[0])
        frames = np.asarray(trace["frame"])
    return np.asarray(returns), frames


def evaluate_agent(env: PendulumSwingup, controller: str, episodes: int, seed: int, want_gif: bool, cfg, params,
                   batch: int = 10, show_progress: bool = True):
    """The TD-MPC agent ``(cfg, params)`` as ``plan`` or ``policy`` controller.

    Runs ``batch`` episodes per jitted call (a progress bar counts them); the GIF is the first episode's.
    """
    keys = jax.random.split(jax.random.key(seed), episodes)  # the same keys as split(PRNGKey(seed)), typed
    returns, frames = [], None
    with tqdm(total=episodes, desc=f"evaluate {controller}", unit="episode", disable=not show_progress) as bar:
        for start in range(0, episodes, batch):
            # the agent's full planner, without exploration noise
            result = agent_episodes(params, keys[start:start + batch], cfg.planner.min_std, False, env=env, cfg=cfg,
                                    controller=controller, horizon=cfg.planner.horizon)
            returns += np.asarray(result.returns).tolist()
            if want_gif and frames is None:
                frames = np.concatenate([np.asarray(result.first_obs[0, None, ..., -3:]), np.asarray(result.frames[0])])
            bar.update(len(result.returns))
    return np.asarray(returns), frames


def evaluate_in_dm_control(env: PendulumSwingup, controller: str, episodes: int, seed: int, cfg=None, params=None,
                           show_progress: bool = True) -> np.ndarray:
    """Returns of ``controller`` (scripted, or the agent ``(cfg, params)`` as plan/policy) in dm_control's own
    pendulum, from the starts and with the random keys of the MJX evaluation at ``seed``; ``env`` renders the
    pixels (and draws the starts)."""
    dm_env = dmc.DmControlSwingup(env)
    if controller == "scripted":
        act, carry = feedback(ScriptedController(env.config)), None
    else:  # as evaluate_agent: the full planner without exploration noise
        act, carry = agent_controller(params, cfg, controller, min_std=cfg.planner.min_std, explore=False,
                                      horizon=cfg.planner.horizon)
    start_angle = jax.jit(lambda k: env.reset(jax.random.split(k)[0]).info["angle"])
    returns = []
    for k in tqdm(jax.random.split(jax.random.key(seed), episodes), desc=f"{controller} in dm_control",
                  unit="episode", disable=not show_progress):
        # episode(): the controller's keys from k; agent_episodes(): from split(k)[1] (both start at reset(split(k)[0]))
        run_key = k if controller == "scripted" else jax.random.split(k)[1]
        returns.append(host_episode(dm_env, act, carry, run_key, float(start_angle(k)))[0])
    return np.asarray(returns)


def write_gif(path: Path, frames: np.ndarray, scale: int = 8, fps: int = 25) -> Path:
    """Upscale (T, H, W, 3) uint8 frames by ``scale`` (nearest) and write an animated GIF atomically."""
    import io

    import imageio.v3 as iio

    big = np.repeat(np.repeat(frames, scale, axis=1), scale, axis=2)
    buf = io.BytesIO()
    iio.imwrite(buf, big, extension=".gif", duration=1000 / fps, loop=0)
    return atomic_write_bytes(path, buf.getvalue())


def build_parser() -> argparse.ArgumentParser:
    p = cli.parser("python -m experiments.evaluate", __doc__)
    p.add_argument("--controller", choices=EVALUATED, default="scripted",
                   help="scripted (state feedback), plan (TD-MPC planner) or policy (TD-MPC policy network)")
    cli.add_checkpoint(p, "TD-MPC agent checkpoint folder for plan/policy, a pruned model too (default: the shipped "
                          "agent)")
    cli.add_integrator(p, agent=False, help="env dynamics of the scripted controller: euler (MuJoCo's; default) or "
                                            "rk4; plan/policy run in their agent's env, and a different value is "
                                            "refused")
    p.add_argument("--backend", choices=BACKENDS, default="mjx",
                   help="mjx (our env; default) or dm_control (dm_control's own pendulum, our renderer for the pixels)")
    cli.add_positive(p, "--batch", 10, "plan/policy: episodes run in parallel per jitted call (>= 1)")
    cli.add_positive(p, "--episodes", 20, "number of episodes (random starts), >= 1")
    cli.add_seed(p, help="PRNG seed: episode i starts from split(PRNGKey(seed))[i]")
    cli.add_out(p, "results.json (and episode.gif)")
    p.add_argument("--gif", action="store_true", help="also write OUT/episode.gif of the first episode")
    cli.add_no_progress(p)
    return p


def run(args) -> dict:
    dm_control = args.backend == "dm_control"
    if dm_control and args.gif:
        raise ValueError("--gif is not supported with --backend dm_control")
    if dm_control and args.controller == "scripted" and args.integrator not in (None, "euler"):
        raise ValueError(f"--integrator {args.integrator}: dm_control's pendulum integrates with euler")
    agent_integrator = None
    if args.controller == "scripted":
        env = cli.free_env(args)
        cfg = params = None
        extra = {"total_params": 0, "checkpoint": None}
    else:
        env = cli.agent_env(args)  # reads and checks the checkpoint's metadata
        agent_integrator = env.config.integrator
        cfg, params = load_agent(cli.checkpoint_path(args))
        extra = {"total_params": count_params(params), "checkpoint": cli.display_path(cli.checkpoint_path(args))}
    out = cli.out_dir(args)
    frames = None
    if dm_control:
        returns = evaluate_in_dm_control(env, args.controller, args.episodes, args.seed, cfg, params,
                                         show_progress=not args.no_progress)
        integrator = dmc.INTEGRATOR
        if agent_integrator not in (None, integrator):
            print(f"note: the agent was trained on {agent_integrator}; dm_control integrates with {integrator}")
    elif args.controller == "scripted":
        returns, frames = evaluate_scripted(env, args.episodes, args.seed, args.gif)
        integrator = env.config.integrator
    else:
        returns, frames = evaluate_agent(env, args.controller, args.episodes, args.seed, args.gif, cfg, params,
                                         args.batch, show_progress=not args.no_progress)
        integrator = env.config.integrator
    extra["agent_integrator"] = agent_integrator
    return_mean, return_std, returns_list = float(np.mean(returns)), float(np.std(returns)), [float(r) for r in returns]
    result = {
        "controller": args.controller,
        "backend": args.backend,
        "integrator": integrator,
        "episodes": args.episodes,
        "seed": args.seed,
        "return_mean": return_mean,
        "return_std": return_std,
        "returns": returns_list,
        **extra,
        # the old names, kept for one release
        "mean_reward": return_mean,
        "std_reward": return_std,
        "rewards": returns_list,
    }
    atomic_write_json(out / "results.json", result)
    if frames is not None:
        write_gif(out / "episode.gif", frames)
    print(f"{'controller':<10} {'backend':<10} {'dynamics':<8} {'episodes':>8} {'mean':>8} {'std':>8} {'min':>6} "
          f"{'max':>6}")
    print(
        f"{args.controller:<10} {args.backend:<10} {integrator:<8} {args.episodes:>8} {result['return_mean']:>8.1f} "
        f"{result['return_std']:>8.1f} {np.min(returns):>6.0f} {np.max(returns):>6.0f}"
    )
    print(f"wrote {out / 'results.json'}")
    return result


main = cli.command(build_parser, run)


if __name__ == "__main__":
    main()
