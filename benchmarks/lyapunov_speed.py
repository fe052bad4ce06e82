"""Speed of the Lyapunov pipeline: the search's closed-loop V evaluation, and training V.

    python -m benchmarks.lyapunov_speed --out benchmarks/results [--population 16 64] [--episodes 5] [--controller policy]

Closed loop: ``population_closed_loop_v`` (``compact_jax.lyapunov.closed_loop``) for P controllers × K episodes ×
125 steps with the default TD-MPC architecture (random weights: the cost does not depend on them), each step the
MJX pendulum (8 physics steps + a 28×28 ray-cast frame), the controller and the dense reference encoder + V.
Training: ``fit_lyapunov`` with the default settings on ``--train-episodes`` latent episodes (200 steps, half of
them perturbed starts) of the scripted swing-up under the same random encoder (what ``experiments.train_lyapunov
--controller scripted`` does), timing the collection and the updates separately. Writes
``lyapunov_speed_<platform>.json``.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.timing import machine_info
from compact_jax.io import atomic_write_json
from compact_jax.lyapunov.closed_loop import population_closed_loop_v
from compact_jax.lyapunov.data import collect_latent_episodes, equilibrium_latents, pendulum_labels, training_starts
from compact_jax.lyapunov.model import LyapunovConfig, init_lyapunov
from compact_jax.lyapunov.train import LyapunovTrainConfig, fit_lyapunov
from compact_jax.tdmpc.config import TDMPCConfig
from compact_jax.tdmpc.model import init_params
from compact_jax.tdmpc.controller import CONTROLLERS
from experiments import cli

LENGTH = 200  # agent steps per training episode, as experiments.train_lyapunov


def _timed(fn, repeats: int) -> tuple[float, list[float]]:
    t0 = time.perf_counter()
    jax.block_until_ready(fn(0))
    first = time.perf_counter() - t0
    times = []
    for r in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(r + 1))
        times.append(time.perf_counter() - t0)
    return first, times


def closed_loop_speed(env, cfg, population: int, episodes: int, controller: str, repeats: int) -> dict:
    ref = init_params(cfg.model, jax.random.key(0))
    # Distinct weights per controller; a vmapped init_params (batched QR of the orthogonal init) can stall on CPU.
    pop = jax.tree.map(lambda x: x[None] * (1.0 + 0.01 * jnp.arange(population).reshape(-1, *[1] * x.ndim)), ref)
    lyap_cfg = LyapunovConfig.for_latent(cfg.model.latent_dim)
    v_variables = init_lyapunov(lyap_cfg, jax.random.key(2), jnp.zeros(cfg.model.latent_dim))

    def one_run(i):
        keys = jax.random.split(jax.random.key(100 + i), episodes)
        return population_closed_loop_v(ref, pop, v_variables, keys, env=env, cfg=cfg, lyap_cfg=lyap_cfg,
                                        controller=controller).v

    first, times = _timed(one_run, repeats)
    steps = population * episodes * env.episode_length
    return {
        "population": population,
        "episodes": episodes,
        "controller": controller,
        "compile_and_first_run_s": round(first, 2),
        "run_s_median": round(float(np.median(times)), 3),
        "agent_steps_per_s": round(steps / float(np.median(times)), 1),
    }


def training_speed(env, cfg, train_episodes: int, seed: int) -> dict:
    ref = init_params(cfg.model, jax.random.key(0))
    starts = training_starts(jax.random.key(seed), train_episodes)
    t0 = time.perf_counter()
    eps = collect_latent_episodes(ref, ref, starts, jax.random.key(seed + 1), env=env, cfg=cfg,
                                  controller="scripted", length=LENGTH)
    jax.block_until_ready(eps)
    collect_s = time.perf_counter() - t0
    data = pendulum_labels(eps["z"], eps["angle"], eps["velocity"])
    z_star, _ = equilibrium_latents(env, ref, cfg.model)
    tcfg = LyapunovTrainConfig.default()
    t0 = time.perf_counter()
    fit_lyapunov(data, z_star, jax.random.key(seed + 2), LyapunovConfig.for_latent(cfg.model.latent_dim), tcfg,
                 progress=False)
    train_s = time.perf_counter() - t0
    return {"train_episodes": train_episodes, "length": LENGTH, "collect_s_incl_compile": round(collect_s, 2),
            "updates": tcfg.steps, "batch_episodes": tcfg.batch_episodes, "train_s_incl_compile": round(train_s, 2)}


def build_parser():
    p = cli.parser("python -m benchmarks.lyapunov_speed", __doc__)
    cli.add_positive(p, "--population", [16, 64], "population sizes P to time", nargs="+")
    cli.add_positive(p, "--episodes", 5, "episodes K per controller (fixed starts)")
    p.add_argument("--controller", choices=CONTROLLERS, default="policy", help="controller of the closed loop")
    cli.add_positive(p, "--repeats", 2, "timed runs per population size (after one warm-up)")
    cli.add_positive(p, "--train-episodes", 128, "episodes of V training data (0: skip)", minimum=0)
    cli.add_seed(p)
    cli.add_integrator(p, agent=False)
    cli.add_out(p, "lyapunov_speed_<platform>.json (benchmarks/results holds the committed ones)")
    return p


def run(args):
    env, cfg = cli.free_env(args), TDMPCConfig.default()
    out = cli.out_dir(args)
    device = jax.devices()[0]
    rows = [closed_loop_speed(env, cfg, n, args.episodes, args.controller, args.repeats) for n in args.population]
    train = training_speed(env, cfg, args.train_episodes, args.seed) if args.train_episodes else None
    result = {
        "benchmark": "lyapunov_speed",
        **machine_info(),
        "integrator": env.config.integrator,
        "closed_loop": rows,
        "training": train,
    }
    path = atomic_write_json(out / f"lyapunov_speed_{device.platform}.json", result)
    print(f"{'P':>4} {'K':>3} {'controller':>10} {'run (s)':>8} {'compile+1st (s)':>16} {'agent-steps/s':>14}")
    for r in rows:
        print(f"{r['population']:>4} {r['episodes']:>3} {r['controller']:>10} {r['run_s_median']:>8.2f} "
              f"{r['compile_and_first_run_s']:>16.1f} {r['agent_steps_per_s']:>14,.0f}")
    if train:
        print(f"V training: collect {train['collect_s_incl_compile']:.1f} s ({train['train_episodes']} episodes), "
              f"{train['updates']} updates {train['train_s_incl_compile']:.1f} s")
    print(f"wrote {path}")
    return result


main = cli.command(build_parser, run)


if __name__ == "__main__":
    main()
