"""COM-PACT's Fig. 2: the Lyapunov function along closed-loop episodes of the trained vs an untrained agent.

    python -m experiments.lyapunov_report --out runs/lyapunov_report [--checkpoint AGENT] [--controller plan]

No training: uses the agent checkpoint and the V shipped beside it (``<checkpoint>/lyapunov``, made by
``python -m experiments.train_lyapunov``). Both agents — the trained one and a freshly initialised one of the same
architecture — run the same ``--episodes`` fixed starts; every observation is scored by V on the latents of the
trained (dense reference) encoder (``compact_jax.lyapunov.closed_loop``).

Writes ``OUT/lyapunov_trained_vs_untrained.png`` (mean V(t) with its min–max band, and the hinge angle as the
physical truth) and ``OUT/results.json`` = ``{"trained": {...}, "untrained": {...}}`` with the aggregate and
per-episode stability metrics (``compact_jax.lyapunov.metrics``) and the local certificate of each agent's latent
closed loop (``compact_jax.lyapunov.certificate``: spectral radius at z*, sampled ball where V decreases).
Exits with status 1 unless the trained agent is stable in every episode with no violation and the untrained one
is not.
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

from compact_jax.io import atomic_write_json
from compact_jax.lyapunov.certificate import local_certificate
from compact_jax.lyapunov.closed_loop import population_closed_loop_v
from compact_jax.lyapunov.io import load_criteria, load_lyapunov, lyapunov_path
from compact_jax.lyapunov.metrics import controller_entry, stability_metrics, to_python
from compact_jax.tdmpc.checkpoint import load_agent
from compact_jax.tdmpc.model import init_params
from compact_jax.tdmpc.controller import CONTROLLERS
from experiments import cli
from experiments.plots import plot_v_traces

AGENTS = ("trained", "untrained")
CERTIFICATE_RADII = (0.05, 0.1, 0.2, 0.5, 1.0, 2.0)
_COLOURS = {"trained": "tab:green", "untrained": "tab:red"}


def build_parser() -> argparse.ArgumentParser:
    p = cli.parser("python -m experiments.lyapunov_report", __doc__)
    cli.add_out(p, "the figure and results.json")
    cli.add_checkpoint(p, "trained agent checkpoint (default: the shipped agent)")
    cli.add_integrator(p, agent=True)
    p.add_argument("--lyapunov", default=None, help="V checkpoint (default: <checkpoint>/lyapunov)")
    cli.add_positive(p, "--episodes", 5, "episodes per agent, from fixed starts (default 5)")
    cli.add_seed(p, help="PRNG seed of the starts (episode k starts from split(PRNGKey(seed), episodes)[k])")
    p.add_argument("--untrained-seed", type=int, default=1, help="PRNG seed of the untrained agent's initialisation")
    p.add_argument("--controller", choices=CONTROLLERS, default="policy",
                   help="how both agents act: the policy alone (default, what the search judges) or the MPPI planner")
    return p


def _fmt(x, spec: str) -> str:
    return "-" if x is None else format(x, spec)


def run(args) -> dict:
    checkpoint = cli.checkpoint_path(args)
    env = cli.agent_env(args)
    cfg, trained = load_agent(checkpoint)
    lyap_cfg, v_variables, metadata = load_lyapunov(
        args.lyapunov if args.lyapunov is not None else lyapunov_path(checkpoint), ref_params=trained)
    criteria = load_criteria(metadata)
    out = cli.out_dir(args)
    untrained = init_params(cfg.model, jax.random.PRNGKey(args.untrained_seed))
    keys = jax.random.split(jax.random.PRNGKey(args.seed), args.episodes)

    population = jax.tree.map(lambda a, b: np.stack([a, b]), trained, untrained)
    print(f"running {args.episodes} episodes of each agent ({args.controller}) ...", flush=True)
    trace = population_closed_loop_v(trained, population, v_variables, keys, env=env, cfg=cfg, lyap_cfg=lyap_cfg,
                                     controller=args.controller)
    trace = jax.tree.map(np.asarray, trace)
    metrics = stability_metrics(trace.v, trace.angle, trace.reward, criteria=criteria)
    certify = jax.vmap(lambda p: local_certificate(p, v_variables, jax.random.PRNGKey(args.seed),
                                                   jnp.asarray(CERTIFICATE_RADII), cfg=cfg, lyap_cfg=lyap_cfg))
    certificates = jax.tree.map(np.asarray, certify(population))
    settings = {"checkpoint": cli.display_path(checkpoint), "controller": args.controller, "episodes": args.episodes,
                "seed": args.seed, "criteria": criteria.to_dict()}
    traces, result = {}, {}
    for i, name in enumerate(AGENTS):
        traces[name] = {"v": trace.v[i], "angle": trace.angle[i]}
        per_episode = {k: v[i] for k, v in metrics["per_episode"].items()}
        result[name] = {
            **controller_entry(metrics["aggregate"], i),
            "per_episode": to_python(per_episode),
            "v": to_python(trace.v[i]),
            "angle_deg": to_python(np.degrees(trace.angle[i])),
            "certificate": {**controller_entry(certificates, i),
                            "radii": list(CERTIFICATE_RADII)},
            "settings": {**settings, **({"untrained_seed": args.untrained_seed} if name == "untrained" else {})},
        }
    atomic_write_json(out / "results.json", result)
    plot_v_traces(out / "lyapunov_trained_vs_untrained.png", traces, _COLOURS,
                  f"Lyapunov function over {args.episodes} episodes ({args.controller})")

    print(f"{'agent':<10} {'stable':>7} {'violations':>10} {'sum_incr':>9} {'settle':>7} {'final_v':>9} "
          f"{'angle settled':>13} {'return':>7} {'rho(J)':>7} {'ball':>5}")
    for name in AGENTS:
        r = result[name]
        print(f"{name:<10} {r['stable_fraction']:>7.2f} {r['violations']:>10} {_fmt(r['sum_increase'], '.3f'):>9} "
              f"{_fmt(r['settle_step_mean'], '.1f'):>7} {_fmt(r['final_v_max'], '.2e'):>9} "
              f"{r['angle_settled_fraction']:>13.2f} {r['return_mean']:>7.1f} "
              f"{r['certificate']['spectral_radius']:>7.3f} {r['certificate']['decrease_radius']:>5.2f}")
    trained_ok = result["trained"]["all_stable"] and result["trained"]["violations"] == 0
    ok = trained_ok and not result["untrained"]["all_stable"]
    print(f"wrote {out / 'results.json'} and {out / 'lyapunov_trained_vs_untrained.png'}")
    print("expectation (trained stable with 0 violations, untrained not):", "met" if ok else "NOT met")
    if not ok:
        raise SystemExit(1)
    return result


main = cli.command(build_parser, run)


if __name__ == "__main__":
    main()
