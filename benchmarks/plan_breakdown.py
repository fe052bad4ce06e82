"""Where the dense planner's time goes on this CPU, and the least it could take at XLA's matrix-product rate.

    python -m benchmarks.plan_breakdown --out DIR [--widths 512 448 416 400 388 384 320] [--reps 20]
                                        [--checkpoint PATH]

Issue 25 asks the dense planner (``tdmpc.planner.plan``, batch 1) for ≤ 1.0 × the latency of TD-MPC's PyTorch
eager planner and ≤ 1.6 × the machine's FLOP floor (``benchmarks.latency`` measures both in one run), and a pruned
planner for a speed-up that tracks its FLOP cut. Nearly all of the dense plan's FLOPs are the hidden products of
the rolled-out MLPs, ``S × w × w`` for the ``S = num_samples`` sampled sequences each iteration rolls out (the
``num_pi_trajs`` policy sequences are rolled out once per plan), so this measures

- ``gemm``: the best GFLOP/s of one ``S × w × w`` product for each ``--widths`` in XLA (20 chained products per
  call, so the dispatch is amortised) and in PyTorch (where installed), on the same threads;
- ``parts``: the planner's pieces at the agent's widths, each jitted alone and run ``iterations`` times as MPPI
  runs them — the latent rollout (``horizon`` × (dynamics + reward)) of the sampled sequences, the same rollout
  with only its matrix products (no biases, no ELUs), the terminal value (π + Q1 + Q2) of all
  ``num_samples + num_pi_trajs`` sequences, one encoder pass — and the whole
  ``plan`` (fastest call, milliseconds); ``fixed_costs`` turns them into the fractions of the plan that shrink
  with pruned MLP widths and those that do not (``benchmarks.latency`` reports them for every planner it times);
- ``bound``: the plan's FLOPs at XLA's best product rate, i.e. its latency if everything else were free,
  beside 1.6 × the floor.

Writes ``OUT/results.json`` and prints a table.
"""

from __future__ import annotations

import os

import jax

jax.config.update("jax_cpu_enable_async_dispatch", False)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks.timing import cpu_machine_info as machine_info, matmul_floor, time_calls  # noqa: E402
from compact_jax.io import atomic_write_json  # noqa: E402
from compact_jax.tdmpc.checkpoint import load_agent  # noqa: E402
from compact_jax.tdmpc.model import TOLD  # noqa: E402
from compact_jax.tdmpc.planner import init_planner_state, plan, plan_flops  # noqa: E402
from experiments import cli  # noqa: E402

CHAIN = 20  # products per timed call in ``gemm``


def _best_ms(fn, reps: int, warmup: int = 3) -> float:
    """The fastest call: a rate's ceiling on a shared machine (as the FLOP floor is measured)."""
    return float(np.min(time_calls(fn, reps, warmup))) * 1e3


def gemm_rates(rows: int, widths: list[int], reps: int, threads: int, seed: int) -> list[dict]:
    """GFLOP/s of ``rows × w × w`` fp32 products in XLA and PyTorch for each width ``w``."""
    rng = np.random.default_rng(seed)
    chained = jax.jit(lambda x, w: jax.lax.scan(lambda c, _: (c @ w * 0.5, None), x, None, length=CHAIN)[0])
    try:
        import torch

        torch.set_num_threads(threads)
    except ImportError:
        torch = None
    out = []
    for w in widths:
        x = rng.standard_normal((rows, w)).astype(np.float32)
        k = (rng.standard_normal((w, w)) / np.sqrt(w)).astype(np.float32)
        xj, kj = jnp.asarray(x), jnp.asarray(k)
        flops = 2 * rows * w * w
        row = {"rows": rows, "width": w,
               "jax_gflops": flops * CHAIN / _best_ms(lambda: chained(xj, kj).block_until_ready(), reps) / 1e6}
        if torch is not None:
            xt, kt = torch.from_numpy(x), torch.from_numpy(k)
            row["torch_gflops"] = flops / _best_ms(lambda: xt @ kt, reps * 5, 10) / 1e6
        out.append(row)
    return out


def plan_parts(cfg, params, reps: int, seed: int) -> dict:
    """Milliseconds per plan call of each piece of the planner (see the module docstring)."""
    pc, model = cfg.planner, TOLD(cfg.model)
    n = pc.num_samples  # rolled out per iteration; the terminal value reads these and the policy's sequences
    rng = np.random.default_rng(seed)
    latent = cfg.model.width("encoder/Dense_0")
    z = jnp.asarray(rng.standard_normal((n + pc.num_pi_trajs, latent)).astype(np.float32))
    a = jnp.asarray(rng.uniform(-1, 1, (pc.horizon, n, cfg.model.action_dim)).astype(np.float32))
    p = params["params"]

    def rollout(zs, actions):
        def step(carry, act):
            zt, ret = carry
            zt, r = model.apply(params, zt, act, method=TOLD.next)
            return (zt, ret + r), None

        return jax.lax.scan(step, (zs[:n], jnp.zeros(n)), actions)[0]

    def products_only(zs, actions):
        def mlp(name, x):
            for i in range(3):
                x = x @ p[name][f"Dense_{i}"]["kernel"]
            return x

        def step(carry, act):
            zt, ret = carry
            za = jnp.concatenate([zt, act], -1)
            return (mlp("dynamics", za), ret + mlp("reward", za)[:, 0]), None

        return jax.lax.scan(step, (zs[:n], jnp.zeros(n)), actions)[0]

    def terminal(zs, actions):
        q1, q2 = model.apply(params, zs, model.apply(params, zs, method=TOLD.pi), method=TOLD.Q)
        return jnp.minimum(q1, q2)

    iters = pc.iterations

    def repeated(fn):  # the piece as MPPI runs it: once per iteration
        def body(c, _):  # every output feeds the carry, so XLA can drop none of the piece's work
            out = fn(z + c, a)
            return c + 1e-6 * sum(x.mean() for x in jax.tree.leaves(out)), None

        return jax.jit(lambda: jax.lax.scan(body, jnp.zeros(()), None, length=iters)[0])

    # fastest call of each piece (as the product rates): separately timed medians on a shared machine do not add
    # up, and the breakdown is their differences
    parts = {name: _best_ms(lambda f=repeated(fn): f().block_until_ready(), reps)
             for name, fn in (("rollout", rollout), ("rollout_products_only", products_only),
                              ("terminal_value", terminal))}
    obs = jnp.asarray(rng.integers(0, 256, cfg.model.obs_shape, dtype=np.uint8))
    encode = jax.jit(lambda o: model.apply(params, o, method=TOLD.encode))
    parts["encode"] = _best_ms(lambda: encode(obs).block_until_ready(), reps)
    state, key = init_planner_state(cfg), jax.random.key(seed)
    parts["plan"] = _best_ms(lambda: plan(params, obs, state, key, cfg)[0].block_until_ready(), reps)
    return parts


def fixed_costs(parts: dict) -> dict:
    """The plan's time split (fractions of ``plan``) into what shrinks with the pruned MLP widths and what does
    not: ``rollout_products`` (the latent rollout's matrix products), ``rollout_elementwise`` (its biases and ELUs:
    the rollout's time beyond its products), ``terminal_value`` (π, Q1, Q2 at the horizon), ``encoder`` (one pass
    per step: the encoder's own widths) and ``per_iteration`` (the rest: sampling, the policy trajectories, top-k,
    the weighted refit, the loops themselves)."""
    plan_ms = parts["plan"]
    rest = plan_ms - parts["rollout"] - parts["terminal_value"] - parts["encode"]
    return {"rollout_products": parts["rollout_products_only"] / plan_ms,
            "rollout_elementwise": (parts["rollout"] - parts["rollout_products_only"]) / plan_ms,
            "terminal_value": parts["terminal_value"] / plan_ms, "encoder": parts["encode"] / plan_ms,
            "per_iteration": rest / plan_ms}


def build_parser():
    p = cli.parser("python -m benchmarks.plan_breakdown", __doc__)
    cli.add_out(p, "results.json")
    cli.add_checkpoint(p)
    p.add_argument("--widths", type=int, nargs="+", default=[512, 480, 448, 416, 400, 388, 384, 352, 320],
                   help="hidden widths w of the S x w x w products to time (default: the dense 512 down to 320)")
    cli.add_positive(p, "--reps", 20, "timed calls per measurement (the parts: median; the product rates: best)")
    cli.add_positive(p, "--threads", len(os.sched_getaffinity(0)), "PyTorch intra-op threads (XLA uses every core)")
    cli.add_seed(p, help="seed of the inputs")
    return p


def run(args) -> dict:
    if any(w < 1 for w in args.widths):
        raise ValueError(f"--widths must be >= 1, got {args.widths}")
    cfg, params = load_agent(args.checkpoint)
    rows = cfg.planner.num_samples
    width = cfg.model.width("dynamics/Dense_1")
    widths = sorted(set(args.widths) | {width}, reverse=True)
    gemm = gemm_rates(rows, widths, args.reps, args.threads, args.seed)
    parts = plan_parts(cfg, params, args.reps, args.seed)
    floor = matmul_floor(args.threads)
    flops = plan_flops(cfg)
    at_width = next(g for g in gemm if g["width"] == width)
    bound_ms = flops / at_width["jax_gflops"] / 1e6
    result = {
        "benchmark": "plan_breakdown", "machine": machine_info(args.threads), "load_average_1m": os.getloadavg()[0],
        "checkpoint": cli.display_path(cli.checkpoint_path(args)), "plan_flops": flops, "sequences": rows,
        "width": width, "gemm": gemm, "parts_ms": parts, "floor_gflops_by_framework": floor,
        "floor_gflops": max(floor.values()),
        "bound": {"plan_ms_at_xla_gemm_rate": bound_ms, "floor_ms": flops / max(floor.values()) / 1e6,
                  "target_floor_ms": 1.6 * flops / max(floor.values()) / 1e6,
                  "non_product_ms": parts["plan"] - bound_ms},
    }
    path = atomic_write_json(cli.out_dir(args) / "results.json", result)
    print(f"[{result['machine']['cpu']}, {args.threads} threads; plan {flops / 1e9:.1f} GFLOP, {rows} sequences]")
    print(f"{'S x w x w':<14} {'XLA GFLOP/s':>12} {'torch GFLOP/s':>14}")
    for g in gemm:
        print(f"{rows} x {g['width']:<8} {g['jax_gflops']:>12.0f} {g.get('torch_gflops', float('nan')):>14.0f}")
    print(f"{'part (per plan call)':<34} {'ms':>8}")
    for name, ms in parts.items():
        print(f"{name:<34} {ms:>8.1f}")
    b = result["bound"]
    print(f"plan FLOPs at XLA's {at_width['jax_gflops']:.0f} GFLOP/s: {b['plan_ms_at_xla_gemm_rate']:.1f} ms; "
          f"1.6 x floor ({result['floor_gflops']:.0f} GFLOP/s): {b['target_floor_ms']:.1f} ms")
    print(f"wrote {path}")
    return result


main = cli.command(build_parser, run)

if __name__ == "__main__":
    main()
