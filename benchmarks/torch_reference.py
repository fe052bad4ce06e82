"""Reference point for the CPU plan latency: TD-MPC's own planner, PyTorch eager, on this machine.

    pip install torch            # not a dependency of compact_jax; this script only
    python -m benchmarks.torch_reference --out benchmarks/results [--plan-calls 30] [--threads 2]

Issue 3's latency target (plan ≤ 120 ms on 2 CPU cores) was set against "a PyTorch eager version of this model";
this measures that version on the box at hand, so ``agent_speed``'s JAX number has a like-for-like reference. The
network is TOLD at the default size (1,548,360 parameters, untrained: latency does not depend on the weights) and
the planner is a line-by-line transcription of TD-MPC's ``TDMPC.plan`` (``nicklashansen/tdmpc``, ``algorithm/
tdmpc.py``): 512 + 25 samples, horizon 5, 6 iterations, 64 elites, under ``torch.no_grad()`` at batch 1, the
action copied to numpy. Also times the pi-only action and one 537 × 512 × 512 matrix product (the planner's
dominant operation) in both frameworks, which shows how much of the plan time is the machine's matmul rate.
Writes ``torch_reference_cpu.json`` and prints a table.
"""

from __future__ import annotations

import os

import numpy as np

from benchmarks.timing import percentiles, time_calls
from compact_jax.io import atomic_write_json
from compact_jax.tdmpc.model import forward_flops
from experiments import cli


def build_told(torch):
    """TD-MPC's ``TOLD`` (``algorithm/helper.py``: ``enc``, ``mlp``, ``q``) for 28×28×9 pixels, action_dim 1."""
    nn = torch.nn

    def mlp(d_in, d_out):
        return nn.Sequential(nn.Linear(d_in, 512), nn.ELU(), nn.Linear(512, 512), nn.ELU(), nn.Linear(512, d_out))

    def q():
        return nn.Sequential(nn.Linear(51, 512), nn.LayerNorm(512), nn.Tanh(), nn.Linear(512, 512), nn.ELU(),
                             nn.Linear(512, 1))

    class TOLD(nn.Module):
        def __init__(self):
            super().__init__()
            self.enc = nn.Sequential(nn.Conv2d(9, 32, 7, stride=2), nn.ReLU(), nn.Conv2d(32, 32, 5), nn.ReLU(),
                                     nn.Conv2d(32, 32, 3), nn.ReLU(), nn.Conv2d(32, 32, 3), nn.ReLU(),
                                     nn.Flatten(), nn.Linear(288, 50))
            self.dyn, self.rew, self.pi_net = mlp(51, 50), mlp(51, 1), mlp(50, 1)
            self.q1, self.q2 = q(), q()

        def h(self, obs):
            return self.enc(obs / 255.0)

        def next(self, z, a):
            x = torch.cat([z, a], dim=-1)
            return self.dyn(x), self.rew(x)

        def pi(self, z, std=0.0):
            mu = torch.tanh(self.pi_net(z))
            if std > 0:
                eps = torch.clamp(torch.randn_like(mu) * std, -0.3, 0.3)
                return torch.clamp(mu + eps, -1 + 1e-6, 1 - 1e-6)
            return mu

        def Q(self, z, a):  # noqa: N802 (TD-MPC's name)
            x = torch.cat([z, a], dim=-1)
            return self.q1(x), self.q2(x)

    return TOLD().eval()


def recomputed_flops(cfg) -> int:
    """The matrix-product FLOPs TD-MPC's planner makes beyond ``compact_jax.tdmpc.planner.plan``'s: it rolls the
    ``num_pi_trajs`` policy sequences through the latent dynamics (and reward) again in every iteration, where
    ``plan`` rolls them out once per plan (``model.forward_flops``)."""
    f, pc = forward_flops(cfg.model), cfg.planner
    return pc.iterations * pc.num_pi_trajs * pc.horizon * (f["dynamics"] + f["reward"])


def build_planner(torch, model, horizon=5, iterations=6, num_samples=512, num_pi_trajs=25, num_elites=64,
                  temperature=0.5, momentum=0.1, min_std=0.05, discount=0.99):
    """TD-MPC's ``plan(obs, eval_mode=True)`` with its state (``_prev_mean``) in a closure."""
    prev = {"mean": None}

    def estimate_value(z, actions):
        g, disc = 0, 1
        for t in range(horizon):
            z, reward = model.next(z, actions[t])
            g += disc * reward
            disc *= discount
        return g + disc * torch.min(*model.Q(z, model.pi(z, min_std)))

    @torch.no_grad()
    def plan(obs, t0):
        z = model.h(obs.unsqueeze(0))
        pi_actions = torch.empty(horizon, num_pi_trajs, 1)
        zp = z.repeat(num_pi_trajs, 1)
        for t in range(horizon):
            pi_actions[t] = model.pi(zp, min_std)
            zp, _ = model.next(zp, pi_actions[t])
        z = z.repeat(num_samples + num_pi_trajs, 1)
        mean, std = torch.zeros(horizon, 1), 2 * torch.ones(horizon, 1)
        if not t0 and prev["mean"] is not None:
            mean[:-1] = prev["mean"][1:]
        for _ in range(iterations):
            actions = torch.clamp(mean.unsqueeze(1) + std.unsqueeze(1) * torch.randn(horizon, num_samples, 1),
                                  -1, 1)
            actions = torch.cat([actions, pi_actions], dim=1)
            value = estimate_value(z, actions).nan_to_num_(0)
            elite_idxs = torch.topk(value.squeeze(1), num_elites, dim=0).indices
            elite_value, elite_actions = value[elite_idxs], actions[:, elite_idxs]
            max_value = elite_value.max(0)[0]
            score = torch.exp(temperature * (elite_value - max_value))
            score /= score.sum(0)
            _mean = torch.sum(score.unsqueeze(0) * elite_actions, dim=1) / (score.sum(0) + 1e-9)
            _std = torch.sqrt(torch.sum(score.unsqueeze(0) * (elite_actions - _mean.unsqueeze(1)) ** 2, dim=1)
                              / (score.sum(0) + 1e-9))
            std = _std.clamp_(min_std, 2)
            mean = momentum * mean + (1 - momentum) * _mean
        score = score.squeeze(1).numpy()
        actions = elite_actions[:, np.random.choice(np.arange(score.shape[0]), p=score / score.sum())]
        prev["mean"] = mean
        return actions[0]

    return plan


def build_parser():
    ap = cli.parser("python -m benchmarks.torch_reference", __doc__)
    cli.add_positive(ap, "--plan-calls", 30, "timed batch-1 plan calls (after 5 warm-up calls)")
    cli.add_positive(ap, "--policy-calls", 2000, "timed batch-1 policy calls")
    cli.add_positive(ap, "--threads", len(os.sched_getaffinity(0)),
                     "torch intra-op threads (default: the CPUs this process may use)")
    cli.add_seed(ap, help="seed of the weights and observations")
    cli.add_out(ap, "torch_reference_cpu.json (benchmarks/results holds the committed one)")
    return ap


def run(args):
    try:
        import torch
    except ImportError as err:
        raise ValueError("benchmarks.torch_reference needs PyTorch (pip install torch); compact_jax does not") \
            from err
    import jax
    import jax.numpy as jnp

    torch.manual_seed(args.seed)
    np.random.seed(args.seed)
    torch.set_num_threads(args.threads)
    model = build_told(torch)
    n_params = sum(p.numel() for p in model.parameters())
    plan = build_planner(torch, model)
    rng = np.random.default_rng(args.seed)
    obs = [torch.from_numpy(rng.integers(0, 256, (9, 28, 28)).astype(np.float32)) for _ in range(8)]
    calls = iter(range(10**9))

    def plan_once():
        i = next(calls)
        plan(obs[i % 8], t0=i == 0).numpy()

    plan_ms = percentiles(time_calls(plan_once, args.plan_calls, 5), 1e3)

    @torch.no_grad()
    def policy_once():
        model.pi(model.h(obs[0].unsqueeze(0))).numpy()

    policy_us = percentiles(time_calls(policy_once, args.policy_calls, 50), 1e6)

    x_t, w_t = torch.ones(537, 512), torch.ones(512, 512)
    mm_torch = float(np.median(time_calls(lambda: x_t @ w_t, 200, 10)))
    x_j, w_j = jnp.ones((537, 512)), jnp.ones((512, 512))
    mm = jax.jit(lambda a, b: a @ b)
    mm_jax = float(np.median(time_calls(lambda: mm(x_j, w_j).block_until_ready(), 200, 10)))
    matmul_flops = 2 * 537 * 512 * 512

    result = {
        "benchmark": "torch_reference", "platform": "cpu", "torch_version": torch.__version__,
        "jax_version": jax.__version__, "threads": args.threads, "cpu_count": os.cpu_count(),
        "load_average_1m": os.getloadavg()[0], "total_params": n_params,
        "plan_latency_ms": plan_ms, "policy_latency_us": policy_us,
        "matmul_537x512x512": {"torch_ms": mm_torch * 1e3, "jax_ms": mm_jax * 1e3,
                               "torch_gflops_per_s": matmul_flops / mm_torch / 1e9,
                               "jax_gflops_per_s": matmul_flops / mm_jax / 1e9},
    }
    path = atomic_write_json(cli.out_dir(args) / "torch_reference_cpu.json", result)
    print(f"[PyTorch {torch.__version__} eager, {args.threads} threads, TOLD {n_params:,} params]")
    print(f"{'measure':<32} {'p50':>10} {'p90':>10}")
    print(f"{'plan, batch 1 (ms)':<32} {plan_ms['p50']:>10.1f} {plan_ms['p90']:>10.1f}")
    print(f"{'policy action, batch 1 (us)':<32} {policy_us['p50']:>10.1f} {policy_us['p90']:>10.1f}")
    mmr = result["matmul_537x512x512"]
    print(f"matmul 537x512x512: torch {mmr['torch_ms']:.2f} ms ({mmr['torch_gflops_per_s']:.0f} GFLOP/s), "
          f"jax {mmr['jax_ms']:.2f} ms ({mmr['jax_gflops_per_s']:.0f} GFLOP/s)")
    print(f"wrote {path}")
    return result


main = cli.command(build_parser, run)


if __name__ == "__main__":
    main()
