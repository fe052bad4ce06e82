"""Evaluate a controller on the pixel pendulum swing-up.

    python -m experiments.evaluate --controller scripted --episodes 20 --seed 0 --out runs/eval_scripted [--gif]

Writes ``OUT/results.json`` (controller, episodes, seed, mean_reward, std_reward, rewards) and, with ``--gif``,
``OUT/episode.gif``: the first episode as the agent sees it (newest RGB frame, upscaled).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import numpy as np

from compact_jax.envs import PendulumSwingup
from compact_jax.envs.rollout import episode, feedback
from compact_jax.envs.scripted import ScriptedController
from compact_jax.io import atomic_write_bytes, atomic_write_json, ensure_out_dir

CONTROLLERS = ("scripted",)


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
    return np.asarray(returns), frames, {}


def write_gif(path: Path, frames: np.ndarray, scale: int = 8, fps: int = 25) -> Path:
    """Upscale (T, H, W, 3) uint8 frames by ``scale`` (nearest) and write an animated GIF atomically."""
    import io

    import imageio.v3 as iio

    big = np.repeat(np.repeat(frames, scale, axis=1), scale, axis=2)
    buf = io.BytesIO()
    iio.imwrite(buf, big, extension=".gif", duration=1000 / fps, loop=0)
    return atomic_write_bytes(path, buf.getvalue())


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.evaluate",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--controller", choices=CONTROLLERS, default="scripted", help="which controller to evaluate")
    p.add_argument("--episodes", type=int, default=20, help="number of episodes (random starts), >= 1")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed: episode i starts from split(PRNGKey(seed))[i]")
    p.add_argument("--out", required=True, help="output folder for results.json (and episode.gif)")
    p.add_argument("--gif", action="store_true", help="also write OUT/episode.gif of the first episode")
    return p


def main(argv=None) -> dict:
    args = build_parser().parse_args(argv)
    if args.episodes < 1:
        raise SystemExit(f"error: --episodes must be >= 1, got {args.episodes}")
    out = ensure_out_dir(args.out)
    env = PendulumSwingup()
    returns, frames, extra = evaluate_scripted(env, args.episodes, args.seed, args.gif)
    result = {
        "controller": args.controller,
        "episodes": args.episodes,
        "seed": args.seed,
        "mean_reward": float(np.mean(returns)),
        "std_reward": float(np.std(returns)),
        "rewards": [float(r) for r in returns],
        **extra,
    }
    atomic_write_json(out / "results.json", result)
    if frames is not None:
        write_gif(out / "episode.gif", frames)
    print(f"{'controller':<10} {'episodes':>8} {'mean':>8} {'std':>8} {'min':>6} {'max':>6}")
    print(
        f"{args.controller:<10} {args.episodes:>8} {result['mean_reward']:>8.1f} {result['std_reward']:>8.1f} "
        f"{np.min(returns):>6.0f} {np.max(returns):>6.0f}"
    )
    print(f"wrote {out / 'results.json'}")
    return result


if __name__ == "__main__":
    sys.exit(main() and 0)
