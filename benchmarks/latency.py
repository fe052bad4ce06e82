"""Batch-1 latency of dense and compacted TD-MPC controllers on every deployment runtime, beside their FLOPs.

    python -m benchmarks.latency --out benchmarks/results/latency [--models RUN/pruned_model ...] [--reps 200]
                                 [--sparsities 20 40] [--round-kept 16] [--controllers policy plan]
                                 [--runtimes jax onnxruntime iree torch] [--plan-reps 20] [--checkpoint PATH]
                                 [--candidates OUT/search/history.json --candidate-sparsities 50 90]

Controllers: the dense agent (``--checkpoint``, default the shipped one), the agent compacted at each
``--sparsities`` target (COM-PACT's uniform coefficient over the component groups, the latent coupling group kept;
``coefficients_for_sparsity``) — each also with hardware-friendly widths: the kept units of ``--round-groups``
(default all component groups) rounded to the nearest multiple of ``--round-kept`` (``pruning.round_kept_units``:
XLA:CPU's convolutions are much slower at odd channel counts, its GEMMs at widths off its tiles: 537 × 388 × 388
ran at 183 GFLOP/s here, 537 × 384 × 384 at 225) — and every saved model of ``--models`` (any agent
checkpoint folder, e.g. an experiment's ``pruned_model/``), and with ``--candidates`` the search candidates nearest
``--candidate-sparsities`` (``candidate_variants``: a plan-mode search before its verification). Each controller's step function
(``compact_jax.tdmpc.controller``; policy ``obs -> action``, plan one MPPI step) runs on

- ``jax``: ``jax.jit`` on XLA:CPU (async dispatch off, so a latency is the call's own);
- ``onnxruntime``: the jax2onnx export (``compact_jax.deploy``), ``--threads`` intra-op threads;
- ``iree``: the IREE llvm-cpu module compiled for this host's CPU, ``--threads`` task workers;
- ``torch``: TD-MPC's own planner and TOLD in PyTorch eager (``benchmarks.torch_reference``), dense only, where
  PyTorch is installed.

Timing: numpy observation in, numpy action out, after warm-up; the planner state is carried from call to call
(as in a control loop) and every call gets a new key. For one controller kind and runtime, calls are interleaved
across the models — one call of each in turn per repeat — so a load change on a shared machine hits dense and
compacted alike; runtimes run one after another (interleaved, their thread pools would compete).
``p50/p90/p99`` in ms. FLOPs are ``compact_jax.pruning.count_flops`` of the very step function (each contraction 2
FLOPs per multiply-add, element-wise work 1 per element, every scan iteration counted; XLA's ``cost_analysis`` counts
a loop body once). ``floor_gflops`` is the best measured rate of a 2048³ fp32 matmul on the same threads (XLA, and
PyTorch where installed); ``flops / floor`` is the latency floor of a controller on this machine.

Writes ``OUT/results.json`` (``machine``, ``floor_gflops``, ``rows`` = one per (model, controller, runtime) with
``model``, ``controller``, ``runtime``, ``sparsity``, ``params``, ``flops``, ``p50_ms``, ``p90_ms``, ``p99_ms``,
plus ``speedups`` (and against PyTorch's dense controller), ``acceptance``, ``plan_breakdown`` (per model, where
its plan's time goes: ``benchmarks.plan_breakdown.fixed_costs``), the embedded-target ``projection`` and
``control_rates`` (per model the highest control rate its p99 fits, measured and projected)), ``OUT/fig1_latency.png`` (COM-PACT
Fig. 1's form: latency per controller and runtime against the 10 / 50 / 100 Hz and 1 kHz control bands, and the
projected latency on embedded CPUs) and prints the tables.
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import jax

jax.config.update("jax_cpu_enable_async_dispatch", False)

import numpy as np  # noqa: E402
from tqdm.auto import tqdm  # noqa: E402

from benchmarks.plan_breakdown import fixed_costs, plan_parts  # noqa: E402
from benchmarks.timing import cpu_machine_info as machine_info, matmul_floor, percentiles  # noqa: E402
from benchmarks.torch_reference import recomputed_flops  # noqa: E402
from compact_jax.deploy.runtimes import (  # noqa: E402
    UnsupportedOpError,
    compile_iree,
    export_onnx,
    export_stablehlo,
    load_controller_model,
    load_runtime,
    missing_runtimes,
)
from compact_jax.io import atomic_savefig, atomic_write_json  # noqa: E402
from compact_jax.pruning import (  # noqa: E402
    COMPONENT,
    LatencyModel,
    coefficients_for_sparsity,
    count_flops,
    find_groups,
    round_kept_units,
)
from compact_jax.pruning.coefficients import n_removed  # noqa: E402
from compact_jax.search.closed_loop import told_closed_loop_fn, told_example_inputs  # noqa: E402
from compact_jax.search.compacted import compacted_agent  # noqa: E402
from compact_jax.tdmpc.checkpoint import load_agent  # noqa: E402
from compact_jax.tdmpc.controller import CONTROLLERS, controller_kind, controller_step, key_sequence  # noqa: E402
from compact_jax.tdmpc.model import TOLD, count_params  # noqa: E402
from experiments import cli  # noqa: E402

RUNTIMES = ("jax", "onnxruntime", "iree", "torch")
BANDS_HZ = (10, 50, 100, 1000)  # control rates: the bands of Fig. 1 and the rate table

# Embedded CPUs for the projection: cores, clock (GHz), peak fp32 FLOP/cycle/core (REFERENCE.md; Cortex-M7: one
# single-precision fused multiply-add per cycle, FPv5-SP), and the published part the figures are for.
TARGETS = {
    "Raspberry Pi 4 (4x Cortex-A72, 1.8 GHz)": (4, 1.8, 8),
    "Raspberry Pi 5 (4x Cortex-A76, 2.4 GHz)": (4, 2.4, 16),
    "Jetson Orin Nano CPU (6x Cortex-A78AE, 1.5 GHz)": (6, 1.5, 16),
    "Cortex-M7 MCU (STM32H7, 480 MHz)": (1, 0.48, 2),
}
PROJECTION_EFFICIENCY = 0.3  # of peak, for batch-1 inference (REFERENCE.md: typically 20-60 %)


@dataclass
class Variant:
    """One controller to time: ``model`` is ``"dense"`` or ``"compacted"``."""

    label: str
    model: str
    cfg: object
    params: object
    sparsity: float
    source: str
    rounded_to: int | None = None
    extra: dict = field(default_factory=dict)


class Caller:
    """One (variant, controller, runtime) with its own planner state and key stream: ``call()`` is one control
    step, numpy in → numpy out."""

    def __init__(self, run, step, observations: list[np.ndarray], seed: int):
        self.run, self.step, self.obs = run, step, observations
        self.keys = key_sequence(seed, 64)
        self.i = 0
        self.inputs = step.initial_inputs(observations[0], self.keys[0])

    def call(self) -> None:
        outputs = self.run(*self.inputs)
        self.i += 1
        self.inputs = self.step.next_inputs(self.inputs, outputs, self.obs[self.i % len(self.obs)],
                                            self.keys[self.i % len(self.keys)])


class TorchCaller:
    """TD-MPC's PyTorch eager TOLD (dense, untrained: latency does not depend on the weights) and planner."""

    def __init__(self, controller: str, observations: list[np.ndarray], threads: int, seed: int):
        import torch

        from benchmarks.torch_reference import build_planner, build_told

        torch.manual_seed(seed)
        torch.set_num_threads(threads)
        self.torch, self.controller = torch, controller
        self.model = build_told(torch)
        self.plan = build_planner(torch, self.model)
        self.obs = [torch.from_numpy(np.ascontiguousarray(o.transpose(2, 0, 1)).astype(np.float32))
                    for o in observations]
        self.i = 0

    def call(self) -> None:
        o = self.obs[self.i % len(self.obs)]
        if controller_kind(self.controller).plans:
            self.plan(o, t0=self.i == 0).numpy()
        else:
            with self.torch.no_grad():
                self.model.pi(self.model.h(o.unsqueeze(0))).numpy()
        self.i += 1


def build_variants(args) -> tuple[list[Variant], object, object]:
    """The dense agent, the sweep's compacted agents (and rounded twins), and the saved ``--models``."""
    cfg, params = load_agent(args.checkpoint)
    dense_params = count_params(params)
    variants = [Variant("dense", "dense", cfg, params, 0.0, cli.display_path(cli.checkpoint_path(args)))]
    groups = find_groups(told_closed_loop_fn(TOLD(cfg.model)), params, *told_example_inputs(cfg.model))
    component = [g.name for g in groups if g.kind == COMPONENT]
    rounded = rounded_groups(args, component)
    for target in args.sparsities:
        c = coefficients_for_sparsity(target / 100.0, groups, component)
        cs = [(None, c)]
        if args.round_kept:
            cs.append((args.round_kept, round_kept_units(groups, c, args.round_kept, rounded, mode="nearest")))
        for multiple, coeffs in cs:
            small_cfg, small = compacted_agent(cfg, params, groups, coeffs)
            s = 1.0 - count_params(small) / dense_params
            label = f"uniform {target:g}%" + (f", widths x{multiple}" if multiple else "")
            variants.append(Variant(label, "compacted", small_cfg, small, s, f"sweep {target:g}%", multiple,
                                    {"widths": dict(small_cfg.model.widths)}))
    variants += candidate_variants(args, cfg, params, groups, rounded, dense_params)
    for path in args.models:
        m_cfg, m_params, info = load_controller_model(path)
        model = "dense" if info["sparsity"] == 0 else "compacted"
        variants.append(Variant(Path(path).parent.name + "/" + Path(path).name, model, m_cfg, m_params,
                                info["sparsity"], cli.display_path(path), None, {"widths": dict(m_cfg.model.widths)}))
    return variants, cfg, groups


def rounded_groups(args, component: list[str]) -> tuple[str, ...]:
    """The component groups ``--round-groups`` names (the latent coupling group stays whole, as in the sweep);
    refused when ``--round-kept`` is on and they name none."""
    rounded = tuple(n for n in component if any(fnmatch.fnmatchcase(n, p) for p in args.round_groups))
    if args.round_kept and not rounded:
        raise ValueError(f"--round-groups {' '.join(args.round_groups)} match none of the component groups "
                         f"{component}")
    return rounded


def candidate_variants(args, cfg, params, groups, rounded: tuple[str, ...], dense_params: int) -> list[Variant]:
    """The search candidates of ``--candidates`` (a coefficient search's ``search/history.json``) nearest each
    ``--candidate-sparsities``, compacted from the dense agent without compensation (a latency does not depend on
    the weights), each also with the kept units of ``rounded`` rounded *up* to ``--round-kept`` (what a search with
    that rounding would verify and save: it removes nothing the candidate did not)."""
    if not args.candidates:
        return []
    history = json.loads(Path(args.candidates).read_text())
    listed = history.get("candidates") if isinstance(history, dict) else None
    found = [c for c in listed if isinstance(c, dict) and isinstance(c.get("c"), list) and len(c["c"]) == len(groups)
             and isinstance(c.get("sparsity"), (int, float))] if isinstance(listed, list) else []
    if not found:
        raise ValueError(f"--candidates: {args.candidates} holds no search candidate for these {len(groups)} "
                         "groups (a search/history.json of a search of this agent)")
    out, source = [], cli.display_path(args.candidates)
    for target in args.candidate_sparsities:
        cand = min(found, key=lambda c: abs(100 * c["sparsity"] - target))
        c = np.asarray(cand["c"], np.float32)
        cs = [(None, c)] + ([(args.round_kept, round_kept_units(groups, c, args.round_kept, rounded))]
                            if args.round_kept else [])
        for multiple, coeffs in cs:
            small_cfg, small = compacted_agent(cfg, params, groups, coeffs)
            s = 1.0 - count_params(small) / dense_params
            label = f"candidate {100 * cand['sparsity']:.0f}%" + (f", widths x{multiple}" if multiple else "")
            out.append(Variant(label, "compacted", small_cfg, small, s,
                               f"{source} generation {cand.get('generation')} (search candidate, not verified)", multiple,
                               {"widths": dict(small_cfg.model.widths)}))
    return out


def step_flops(cfg, params, controller: str, inputs: list[np.ndarray]) -> int:
    """``count_flops`` of the controller's step function at these inputs."""
    return count_flops(lambda p, *xs: controller_step(cfg, p, controller).fn(*xs), params, *inputs)


def make_callers(variants, controller, runtimes, observations, threads, seed, bar) -> list[tuple[dict, object]]:
    """``[(row stub, caller)]`` for every variant × runtime of one controller kind (exports compiled here)."""
    out = []
    for v in variants:
        step = controller_step(v.cfg, v.params, controller)
        inputs = step.initial_inputs(observations[0], key_sequence(seed, 1)[0])
        base = {"label": v.label, "model": v.model, "controller": controller, "sparsity": v.sparsity,
                "params": count_params(v.params), "flops": step_flops(v.cfg, v.params, controller, inputs),
                "source": v.source, "kept_rounded_to": v.rounded_to, **v.extra}
        exported = export_stablehlo(step.fn, *inputs) if {"onnxruntime", "iree"} & set(runtimes) else None
        for runtime in runtimes:
            if runtime == "torch":
                continue
            start = time.perf_counter()
            if runtime == "jax":
                run = load_runtime("jax", step.fn)
            elif runtime == "onnxruntime":
                run = load_runtime("onnxruntime", export_onnx(step.fn, *inputs), threads)
            else:
                run = load_runtime("iree", compile_iree(exported), threads)
            caller = Caller(run, step, observations, seed)
            caller.call()  # compile / first call
            out.append(({**base, "runtime": runtime, "build_s": time.perf_counter() - start}, caller))
            bar.update(1)
        if "torch" in runtimes and v.label == "dense":
            start = time.perf_counter()
            caller = TorchCaller(controller, observations, threads, seed)
            caller.call()
            extra = recomputed_flops(v.cfg) if controller_kind(controller).plans else 0
            out.append(({**base, "runtime": "torch", "build_s": time.perf_counter() - start, "flops": base["flops"]
                         + extra, "note": "TD-MPC's PyTorch TOLD and planner, untrained weights; its planner rolls "
                                          "the policy sequences out in every iteration (flops: ours + those)"},
                        caller))
            bar.update(1)
    return out


def interleaved(callers: list, reps: int, warmup: int, desc: str) -> list[list[float]]:
    """Per caller, the times of ``reps`` calls, one call of each caller in turn per repeat."""
    for _ in range(warmup):
        for c in callers:
            c.call()
    times = [[] for _ in callers]
    for _ in tqdm(range(reps), desc=desc, unit="round", leave=False):
        for j, c in enumerate(callers):
            start = time.perf_counter()
            c.call()
            times[j].append(time.perf_counter() - start)
    return times


def plan_breakdowns(variants: list[Variant], args) -> list[dict]:
    """Per model, where its plan's time goes on JAX (``benchmarks.plan_breakdown.plan_parts``, milliseconds, and
    ``fixed_costs``, fractions): why a pruned planner's speed-up falls short of its FLOP ratio — the encoder, the
    per-iteration work and the element-wise work shrink less than the products, or not at all."""
    out = []
    for v in tqdm(variants, desc="plan breakdown", unit="model", leave=False):
        parts = plan_parts(v.cfg, v.params, args.plan_reps, args.seed)
        out.append({"label": v.label, "sparsity": v.sparsity, "parts_ms": parts, "fractions": fixed_costs(parts)})
    return out


def summarise(rows: list[dict], floor_gflops: float) -> tuple[list[dict], dict]:
    """Speed-ups of every compacted row over the dense row of its controller and runtime, beside the FLOP ratio;
    the acceptance ratios of the dense planner (vs PyTorch eager, vs this machine's FLOP floor)."""
    dense = {(r["controller"], r["runtime"]): r for r in rows if r["label"] == "dense"}
    speedups = []
    for r in rows:
        d = dense.get((r["controller"], r["runtime"]))
        if r["model"] != "compacted" or d is None:
            continue
        speedup, flop_ratio = d["p50_ms"] / r["p50_ms"], d["flops"] / r["flops"]
        entry = {"label": r["label"], "controller": r["controller"], "runtime": r["runtime"],
                 "sparsity": r["sparsity"], "speedup_p50": speedup, "flop_ratio": flop_ratio,
                 "speedup_over_flop_ratio": speedup / flop_ratio}
        t = dense.get((r["controller"], "torch"))
        if t is not None:  # against TD-MPC's own dense controller in PyTorch eager (issue 25: >= 0.5 x the ratio)
            entry.update({"speedup_over_torch_dense": t["p50_ms"] / r["p50_ms"],
                          "over_torch_over_flop_ratio": t["p50_ms"] / r["p50_ms"] / flop_ratio})
        speedups.append(entry)
    acceptance = {}
    for controller in ("plan", "policy"):
        j, t = dense.get((controller, "jax")), dense.get((controller, "torch"))
        if j is None:
            continue
        entry = {"jax_p50_ms": j["p50_ms"], "floor_ms": j["flops"] / floor_gflops / 1e6,
                 "jax_over_floor": j["p50_ms"] / (j["flops"] / floor_gflops / 1e6)}
        best = min((r for r in rows if r["label"] == "dense" and r["controller"] == controller
                    and r["runtime"] != "torch"), key=lambda r: r["p50_ms"])
        entry.update({"best_runtime": best["runtime"], "best_p50_ms": best["p50_ms"],
                      "best_over_floor": best["p50_ms"] / entry["floor_ms"]})
        if t is not None:
            entry.update({"torch_p50_ms": t["p50_ms"], "jax_over_torch": j["p50_ms"] / t["p50_ms"],
                          "best_over_torch": best["p50_ms"] / t["p50_ms"]})
        acceptance[controller] = entry
    return speedups, acceptance


def projection(rows: list[dict]) -> list[dict]:
    """Projected batch-1 latency on embedded CPUs: FLOPs / (cores × GHz × FLOP/cycle × efficiency) — a
    projection from published peaks, not a measurement."""
    out, seen = [], set()
    for r in rows:
        key = (r["label"], r["controller"])
        if key in seen or r["runtime"] == "torch":
            continue
        seen.add(key)
        for target, (cores, ghz, per_cycle) in TARGETS.items():
            peak = cores * ghz * per_cycle
            out.append({"label": r["label"], "controller": r["controller"], "sparsity": r["sparsity"],
                        "flops": r["flops"], "params": r["params"], "target": target, "peak_gflops": peak,
                        "efficiency": PROJECTION_EFFICIENCY,
                        "projected_ms": r["flops"] / (peak * PROJECTION_EFFICIENCY * 1e9) * 1e3,
                        "weights_mb": 4 * r["params"] / 1e6})
    return out


def fastest_rate(ms: float) -> int | None:
    """The highest of ``BANDS_HZ`` whose control period ``ms`` fits in, or None (slower than the slowest)."""
    met = [hz for hz in BANDS_HZ if ms <= 1e3 / hz]
    return max(met) if met else None


def control_rates(rows: list[dict], proj: list[dict]) -> list[dict]:
    """Which controller meets which control rate: per (controller kind, model), the runtime with the lowest p99 on
    this CPU (a rate must hold for nearly every step, so p99, not p50) and the highest rate of ``BANDS_HZ`` it fits;
    beside it, per embedded target, the PROJECTED latency (``projection``) and its rate."""
    out = []
    for key in dict.fromkeys((r["controller"], r["label"]) for r in rows if r["runtime"] != "torch"):
        measured = [r for r in rows if (r["controller"], r["label"]) == key and r["runtime"] != "torch"]
        best = min(measured, key=lambda r: r["p99_ms"])
        projected = {p["target"]: {"projected_ms": p["projected_ms"], "rate_hz": fastest_rate(p["projected_ms"])}
                     for p in proj if (p["controller"], p["label"]) == key}
        out.append({"controller": key[0], "label": key[1], "sparsity": best["sparsity"], "flops": best["flops"],
                    "runtime": best["runtime"], "p50_ms": best["p50_ms"], "p99_ms": best["p99_ms"],
                    "rate_hz": fastest_rate(best["p99_ms"]), "projected": projected})
    return out


def plot_fig1(path: Path, rows: list[dict], proj: list[dict]) -> None:
    """Latency per controller and runtime (measured, p50 with p90 whiskers) and projected on embedded CPUs,
    against the 10 / 50 / 100 Hz and 1 kHz control periods (log scale)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runtimes = [rt for rt in RUNTIMES if any(r["runtime"] == rt for r in rows)]
    labels = list(dict.fromkeys(r["label"] for r in rows))
    controllers = [c for c in CONTROLLERS if any(r["controller"] == c for r in rows)]  # a panel for each timed one
    fig, axes = plt.subplots(1, len(controllers) + 1, figsize=(4.5 + 6.5 * len(controllers), 6.5),
                             gridspec_kw={"width_ratios": [2] * len(controllers) + [1.6]})
    colours = dict(zip(runtimes, ("tab:blue", "tab:orange", "tab:green", "tab:red")))
    for ax, controller in zip(axes[:-1], controllers):
        width = 0.8 / max(1, len(runtimes))
        for k, rt in enumerate(runtimes):
            xs, ys, err = [], [], []
            for i, lab in enumerate(labels):
                hit = [r for r in rows if r["label"] == lab and r["runtime"] == rt and r["controller"] == controller]
                if hit:
                    xs.append(i + (k - (len(runtimes) - 1) / 2) * width)
                    ys.append(hit[0]["p50_ms"])
                    err.append(hit[0]["p90_ms"] - hit[0]["p50_ms"])
            if xs:
                ax.bar(xs, ys, width, yerr=[np.zeros(len(err)), err], color=colours[rt], label=rt, capsize=2)
        _bands(ax)
        ax.set_yscale("log")
        ax.set_xticks(range(len(labels)), labels, rotation=35, ha="right", fontsize=8)
        ax.set(title=f"{controller}: measured on this CPU (p50, p90 whisker)", ylabel="latency (ms)")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8, loc="best")
    ax = axes[-1]
    targets = list(TARGETS)
    for controller in controllers:
        marker = {"policy": "o", "plan": "s"}.get(controller, "^")
        for lab in ("dense", *[lab for lab in labels if lab != "dense"][:2]):
            hit = [p for p in proj if p["label"] == lab and p["controller"] == controller]
            if hit:
                ax.plot(range(len(hit)), [p["projected_ms"] for p in hit], marker=marker, ls="-" if lab == "dense"
                        else "--", label=f"{controller}, {lab}")
    _bands(ax)
    ax.set_yscale("log")
    ax.set_xticks(range(len(targets)), [t.split(" (")[0] for t in targets], rotation=35, ha="right", fontsize=8)
    ax.set(title=f"PROJECTION at {PROJECTION_EFFICIENCY:.0%} of peak", ylabel="projected latency (ms)")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7)
    fig.tight_layout()
    atomic_savefig(fig, path)
    plt.close(fig)


def _bands(ax) -> None:
    for hz, style in zip(BANDS_HZ, (":", "--", "-.", (0, (1, 3)))):
        ax.axhline(1e3 / hz, color="k", ls=style, lw=0.9)
        ax.annotate(f"{hz:g} Hz", (1.0, 1e3 / hz), xycoords=("axes fraction", "data"), ha="right", va="bottom",
                    fontsize=8)


def build_parser() -> argparse.ArgumentParser:
    p = cli.parser("python -m benchmarks.latency", __doc__)
    cli.add_out(p, "results.json and fig1_latency.png (or latency_model.json with --profile-groups)")
    p.add_argument("--models", nargs="+", default=[],
                   help="saved controllers to time as well: agent checkpoint folders (e.g. OUT/pruned_model of "
                        "experiments.sparsity_target / stability_boundary)")
    p.add_argument("--candidates", default=None, metavar="HISTORY",
                   help="a coefficient search's search/history.json: also time its candidates nearest each "
                        "--candidate-sparsities (compacted, not verified; e.g. a plan-mode search whose verification "
                        "is still to come), each with its rounded twin")
    p.add_argument("--candidate-sparsities", type=cli.finite_float, nargs="+", default=[50.0, 90.0],
                   help="percent of TOLD: the candidates of --candidates to time (default 50 90)")
    p.add_argument("--sparsities", type=cli.finite_float, nargs="*", default=[20.0, 40.0],
                   help="sweep: target sparsities (percent of all parameters, component groups) to compact the "
                        "dense agent at")
    p.add_argument("--round-kept", type=int, default=16,
                   help="also time each sweep controller with hardware-friendly widths: the kept units of "
                        "--round-groups rounded to the nearest multiple of this (default 16: at 40 %% the MLPs keep "
                        "384 of 512 units instead of 388 and the convs 32 channels instead of 25; 0: don't)")
    p.add_argument("--round-groups", nargs="+", default=["*"],
                   help="shell patterns of the component groups --round-kept rounds (default '*': all of them; "
                        "e.g. 'encoder/Conv_*'; the latent coupling group is never rounded)")
    p.add_argument("--controllers", nargs="+", choices=CONTROLLERS, default=list(CONTROLLERS),
                   help="controller kinds to time")
    p.add_argument("--runtimes", nargs="+", choices=RUNTIMES, default=list(RUNTIMES),
                   help="runtimes to time (torch: the dense PyTorch eager reference, skipped if not installed)")
    cli.add_positive(p, "--reps", 200, "timed batch-1 policy calls per (controller, runtime)")
    cli.add_positive(p, "--plan-reps", 20, "timed batch-1 plan calls per (controller, runtime)")
    cli.add_positive(p, "--threads", len(os.sched_getaffinity(0)),
                     "intra-op threads of onnxruntime, IREE and PyTorch (XLA uses every core it may)")
    p.add_argument("--profile-groups", action="store_true",
                   help="instead: measure the per-group latency model of each --controllers kind on the first of "
                        "--runtimes (each component group alone pruned by half, kept units rounded to --round-kept) "
                        "and write OUT/latency_model.json")
    p.add_argument("--xla-flags-variants", nargs="*", default=[], metavar="FLAGS",
                   help="also time the jax runtime under each of these XLA flag sets (one subprocess each, same "
                        "models; rows get xla_flags), written without the leading dashes, flags of one set separated "
                        "by spaces, e.g. xla_cpu_use_onednn=true "
                        "'xla_cpu_use_xnnpack=true xla_cpu_enable_fast_math=true'")
    cli.add_checkpoint(p, "dense agent checkpoint (default: the shipped agent)")
    cli.add_seed(p, help="seed of the observations and planner keys")
    return p


def profile_groups(args, dense: Variant, groups, runtime: str, observations, out: Path) -> dict:
    """``benchmarks.latency --profile-groups``: per controller kind, the dense step and the step with each
    component group alone pruned by half (kept units rounded up to ``--round-kept``), timed interleaved on
    ``runtime``; ``ms_per_unit`` = latency saved / units removed (``compact_jax.pruning.latency_model``). A group
    that leaves the step's FLOPs unchanged (the policy reads no dynamics, reward or Q) is free without timing."""
    component = [i for i, g in enumerate(groups) if g.kind == COMPONENT]
    models, rows = {}, []
    for controller in args.controllers:
        dense_step = controller_step(dense.cfg, dense.params, controller)
        inputs = dense_step.initial_inputs(observations[0], key_sequence(args.seed, 1)[0])
        dense_flops = step_flops(dense.cfg, dense.params, controller, inputs)
        variants, removed = [Variant("dense", "dense", dense.cfg, dense.params, 0.0, dense.source)], {}
        for i in component:
            c = np.zeros(len(groups), np.float32)
            c[i] = 0.5
            if args.round_kept:
                c = round_kept_units(groups, c, args.round_kept, (groups[i].name,))
            n = int(n_removed(groups[i], c[i]))
            if n == 0:
                continue
            small_cfg, small = compacted_agent(dense.cfg, dense.params, groups, c)
            if step_flops(small_cfg, small, controller, inputs) == dense_flops:
                removed[groups[i].name] = (n, None)
                continue
            variants.append(Variant(groups[i].name, "compacted", small_cfg, small, 0.0, "profile"))
            removed[groups[i].name] = (n, len(variants) - 1)
        with tqdm(total=len(variants), desc=f"profile {controller}: compile", unit="controller") as bar:
            pairs = make_callers(variants, controller, [runtime], observations, args.threads, args.seed, bar)
        reps, warmup = (args.plan_reps, 2) if controller_kind(controller).plans else (args.reps, 20)
        times = interleaved([c for _, c in pairs], reps, warmup, f"profile {controller}")
        p50 = [float(np.median(t)) * 1e3 for t in times]
        slopes = {name: 0.0 if j is None else (p50[0] - p50[j]) / n for name, (n, j) in removed.items()}
        info = {"controller": controller, "runtime": runtime, "threads": args.threads, "reps": reps,
                "round_kept": args.round_kept, "machine": machine_info(args.threads),
                "load_average": list(os.getloadavg())}
        models[controller] = LatencyModel(p50[0], tuple(slopes.items()), tuple(info.items())).to_dict()
        rows += [{"controller": controller, "group": name, "units_removed": n,
                  "p50_ms": None if j is None else p50[j], "ms_per_unit": slopes[name]}
                 for name, (n, j) in removed.items()]
        print(f"[{controller} on {runtime}: dense p50 {p50[0]:.3f} ms]")
        for name, (n, j) in removed.items():
            print(f"  {name:<28} -{n:>4} units  {'(not read)' if j is None else f'{p50[j]:9.3f} ms'}  "
                  f"{1e3 * slopes[name]:8.2f} us/unit")
    path = atomic_write_json(out / "latency_model.json", models)
    atomic_write_json(out / "results.json", {"benchmark": "latency --profile-groups", "rows": rows,
                                             "machine": machine_info(args.threads)})
    print(f"wrote {path}")
    return models


def xla_variant_rows(args, out: Path) -> list[dict]:
    """The jax rows of this benchmark rerun in a subprocess per ``--xla-flags-variants`` entry (XLA reads its
    flags once per process), each with its ``xla_flags``."""
    import subprocess
    import sys

    rows = []
    for i, flags in enumerate(args.xla_flags_variants):
        sub = out / f"xla_variant_{i}"
        cmd = [sys.executable, "-m", "benchmarks.latency", "--out", str(sub), "--runtimes", "jax",
               "--controllers", *args.controllers, "--reps", str(args.reps), "--plan-reps", str(args.plan_reps),
               "--round-kept", str(args.round_kept), "--round-groups", *args.round_groups,
               "--threads", str(args.threads), "--seed", str(args.seed),
               "--sparsities", *[str(x) for x in args.sparsities]]
        cmd += ["--models", *args.models] if args.models else []
        cmd += ["--checkpoint", args.checkpoint] if args.checkpoint else []
        extra = " ".join("--" + f.lstrip("-") for f in flags.split())
        env = {**os.environ, "XLA_FLAGS": " ".join([os.environ.get("XLA_FLAGS", ""), extra]).strip()}
        done = subprocess.run(cmd, env=env, capture_output=True, text=True)
        if done.returncode != 0:
            last = (done.stderr.strip().splitlines() or ["?"])[-1]
            raise ValueError(f"--xla-flags-variants {flags!r} failed: {last}")
        rows += json.loads((sub / "results.json").read_text())["rows"]
    return rows


def run(args) -> dict:
    if args.round_kept < 0 or any(not 0 < x < 100 for x in args.sparsities):
        raise ValueError(f"--round-kept must be >= 0 and --sparsities in (0, 100), got {args.round_kept}, "
                         f"{args.sparsities}")
    runtimes = list(args.runtimes)
    if "torch" in runtimes:
        try:
            import torch  # noqa: F401
        except ImportError:
            print("torch is not installed: no PyTorch eager reference rows")
            runtimes.remove("torch")
    missing = missing_runtimes(runtimes)
    if missing:
        raise ValueError(f"missing packages {missing}: pip install 'compact_jax[deploy]'")
    for path in args.models:
        if not Path(path).exists():
            raise FileNotFoundError(f"--models: no TD-MPC checkpoint at {path}")
    if args.candidates and not Path(args.candidates).is_file():
        raise FileNotFoundError(f"--candidates: no search history at {args.candidates}")
    variants, cfg, groups = build_variants(args)
    out = cli.out_dir(args)

    rng = np.random.default_rng(args.seed)
    observations = [rng.integers(0, 256, cfg.model.obs_shape, dtype=np.uint8) for _ in range(8)]
    if args.profile_groups:
        return profile_groups(args, variants[0], groups, runtimes[0], observations, out)
    load_before = os.getloadavg()
    rows = []
    n_callers = len(args.controllers) * (len(variants) * len([r for r in runtimes if r != "torch"])
                                         + ("torch" in runtimes))
    with tqdm(total=n_callers, desc="export + compile", unit="controller") as bar:
        callers = {}
        for controller in args.controllers:
            try:
                callers[controller] = make_callers(variants, controller, runtimes, observations, args.threads,
                                                   args.seed, bar)
            except UnsupportedOpError as e:
                raise cli.fail(str(e)) from None
    floor = matmul_floor(args.threads)
    for controller, pairs in callers.items():
        reps, warmup = (args.plan_reps, 2) if controller_kind(controller).plans else (args.reps, 20)
        for runtime in runtimes:  # runtimes one after another: their thread pools would compete if interleaved
            block = [(row, c) for row, c in pairs if row["runtime"] == runtime]
            times = interleaved([c for _, c in block], reps, warmup, f"time {controller} on {runtime}")
            for (row, _), t in zip(block, times):
                q = percentiles(t, 1e3, (50, 90, 99))
                rows.append({**row, "p50_ms": q["p50"], "p90_ms": q["p90"], "p99_ms": q["p99"],
                             "mean_ms": q["mean"], "n": q["n"], "xla_flags": os.environ.get("XLA_FLAGS", "")
                             if runtime == "jax" else None})
    floor_gflops = max(floor.values())
    breakdown = plan_breakdowns(variants, args) if any(controller_kind(c).plans for c in args.controllers) else []
    speedups, acceptance = summarise(rows, floor_gflops)
    variant_rows = xla_variant_rows(args, out) if args.xla_flags_variants else []
    proj = projection(rows)
    result = {
        "benchmark": "latency",
        "machine": {**machine_info(args.threads),
                    "load_average_before_after": [list(load_before), list(os.getloadavg())]},
        "floor_gflops": floor_gflops,
        "floor_gflops_by_framework": floor,
        "reps": {"policy": args.reps, "plan": args.plan_reps, "interleaved": True},
        "rows": rows,
        "xla_flags_variant_rows": variant_rows,
        "speedups": speedups,
        "plan_breakdown": breakdown,
        "acceptance": acceptance,
        "projection": proj,
        "control_rates": control_rates(rows, proj),
        "projection_note": f"PROJECTION, not measured: FLOPs / (cores x GHz x peak FLOP/cycle x "
                           f"{PROJECTION_EFFICIENCY:.0%})",
    }
    path = atomic_write_json(out / "results.json", result)
    plot_fig1(out / "fig1_latency.png", rows, proj)
    print_tables(result)
    print(f"wrote {path} and {out / 'fig1_latency.png'}")
    return result


def main(argv=None) -> dict:
    return cli.main(run, build_parser(), argv)


def print_tables(result: dict) -> None:
    m = result["machine"]
    print(f"[{m['cpu']} ({m['isa']}), {m['threads']} threads, load {m['load_average_before_after'][0][0]:.1f} -> "
          f"{m['load_average_before_after'][1][0]:.1f}; floor {result['floor_gflops']:.0f} GFLOP/s "
          f"{ {k: round(v) for k, v in result['floor_gflops_by_framework'].items()} }]")
    head = f"{'controller':<10} {'model':<28} {'runtime':<12} {'sparsity':>8} {'params':>10} {'MFLOP':>10} " \
           f"{'p50 ms':>9} {'p90 ms':>9} {'p99 ms':>9}"
    print(head + "\n" + "-" * len(head))
    for r in result["rows"]:
        print(f"{r['controller']:<10} {r['label']:<28} {r['runtime']:<12} {100 * r['sparsity']:>7.1f}% "
              f"{r['params']:>10,} {r['flops'] / 1e6:>10.1f} {r['p50_ms']:>9.3f} {r['p90_ms']:>9.3f} "
              f"{r['p99_ms']:>9.3f}")
    print(f"\n{'controller':<10} {'model':<28} {'runtime':<12} {'speed-up':>8} {'FLOP ratio':>10} "
          f"{'speed-up / FLOP ratio':>22} {'vs torch dense / ratio':>23}")
    for s in result["speedups"]:
        vs_torch = s.get("over_torch_over_flop_ratio")
        print(f"{s['controller']:<10} {s['label']:<28} {s['runtime']:<12} {s['speedup_p50']:>7.2f}x "
              f"{s['flop_ratio']:>9.2f}x {s['speedup_over_flop_ratio']:>22.2f} "
              f"{'-' if vs_torch is None else f'{vs_torch:.2f}':>23}")
    for controller, a in result["acceptance"].items():
        line = (f"\ndense {controller}: jax {a['jax_p50_ms']:.2f} ms = {a['jax_over_floor']:.2f}x the FLOP floor "
                f"({a['floor_ms']:.2f} ms; target <= 1.6); best runtime {a['best_runtime']} {a['best_p50_ms']:.2f} ms "
                f"= {a['best_over_floor']:.2f}x")
        if "torch_p50_ms" in a:
            line += (f"; PyTorch eager {a['torch_p50_ms']:.2f} ms: jax/torch {a['jax_over_torch']:.2f}, "
                     f"best/torch {a['best_over_torch']:.2f} (target <= 1.0)")
        print(line)
    for r in result.get("xla_flags_variant_rows", []):
        print(f"XLA_FLAGS={r['xla_flags']!r}: {r['controller']} {r['label']} jax p50 {r['p50_ms']:.3f} ms")
    if result.get("plan_breakdown"):
        names = list(result["plan_breakdown"][0]["fractions"])
        print("\nplan on jax, where the time goes (fractions of the plan): " + ", ".join(names))
        for b in result["plan_breakdown"]:
            print(f"  {b['label']:<28} plan {b['parts_ms']['plan']:>8.2f} ms  "
                  + "  ".join(f"{b['fractions'][n]:.2f}" for n in names))
    print("\ncontrol rate met (p99 within the period) on this CPU, and PROJECTED on embedded CPUs:")
    print(f"{'controller':<10} {'model':<28} {'runtime':<12} {'p99 ms':>9} {'rate':>8} "
          + " ".join(f"{t.split(' (')[0]:>22}" for t in TARGETS))
    for c in result["control_rates"]:
        rates = " ".join(f"{_hz(c['projected'].get(t, {}).get('rate_hz')):>22}" for t in TARGETS)
        print(f"{c['controller']:<10} {c['label']:<28} {c['runtime']:<12} {c['p99_ms']:>9.3f} "
              f"{_hz(c['rate_hz']):>8} {rates}")
    print(f"\n{result['projection_note']}")
    print(f"{'controller':<10} {'model':<28} " + " ".join(f"{t.split(' (')[0]:>22}" for t in TARGETS))
    for key in dict.fromkeys((p["controller"], p["label"]) for p in result["projection"]):
        vals = [p for p in result["projection"] if (p["controller"], p["label"]) == key]
        print(f"{key[0]:<10} {key[1]:<28} " + " ".join(f"{p['projected_ms']:>19.2f} ms" for p in vals))


def _hz(rate: int | None) -> str:
    return f"{rate:g} Hz" if rate else f"< {min(BANDS_HZ):g} Hz"


if __name__ == "__main__":
    main()
