"""Rebuild the results tables from the committed results files: ``docs/results.md`` and the README's summary.

    python -m experiments.report            # rewrite docs/results.md and the README's table
    python -m experiments.report --check    # exit 1 if either differs from a fresh generation

Reads every ``experiments/results/**/results.json`` and ``benchmarks/results/**/*.json`` of this repository (sorted
by path), picks a few headline fields per kind of record (a coefficient search, a verdict validation, an export, an
evaluation, the return bound, Table 3, the component sensitivity, each benchmark) and writes them as Markdown tables:
all of them to ``docs/results.md``, the coefficient searches to the README between ``<!-- results:begin -->`` and
``<!-- results:end -->``. A field a record does not have prints as "—", so records of every schema render side by
side; the machine a number came from is shown where its record names one. The output depends only on the files:
paths sorted, floats at fixed precision, no dates.

Run it after any run that writes into ``experiments/results/`` or ``benchmarks/results/`` and commit the two files
with the results; ``tests/test_report.py`` fails while they disagree.

No ``--out``, unlike every other command: what this one writes is part of the repository (the committed
``docs/results.md`` and the README beside the results they are made from), so its destination is fixed.
Bad input (a results file that is not valid JSON, a README without the markers) is one line ``error: ...`` and exit
status 2, with nothing written; ``--check`` finding a difference is one line ``error: ...`` and exit status 1.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from compact_jax.io import atomic_write_text

ROOT = Path(__file__).resolve().parents[1]
RESULTS_MD = Path("docs/results.md")
README = Path("README.md")
BEGIN, END = "<!-- results:begin -->", "<!-- results:end -->"
EXPERIMENT_FILES = ("experiments/results", "results.json")  # (folder, file-name pattern), searched recursively
BENCHMARK_FILES = ("benchmarks/results", "*.json")
MISSING = "—"
COMMAND = "python -m experiments.report"

Record = tuple[str, dict[str, Any]]  # (path relative to the repository, parsed JSON)


# -- reading ------------------------------------------------------------------------------------------------------
def result_paths(root: Path = ROOT) -> list[str]:
    """Every results file the report reads, relative to ``root`` (POSIX), sorted."""
    out = []
    for folder, pattern in (EXPERIMENT_FILES, BENCHMARK_FILES):
        base = root / folder
        if base.is_dir():
            out += [p.relative_to(root).as_posix() for p in base.rglob(pattern) if p.is_file()]
    return sorted(out)


def load_records(root: Path = ROOT) -> list[Record]:
    """``(path, record)`` of every results file whose content is a JSON object; a file that is not valid JSON is
    bad input (``ValueError`` naming it)."""
    records = []
    for rel in result_paths(root):
        try:
            data = json.loads((root / rel).read_text(encoding="utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise ValueError(f"{rel} is not valid JSON ({e})") from None
        if isinstance(data, dict):
            records.append((rel, data))
    return records


def get(record: Any, *paths: str) -> Any:
    """The first of the dotted ``paths`` (``"verification.gate.k"``; an integer part indexes a list) that ``record``
    has and that is not ``None``; ``None`` if none."""
    for path in paths:
        x = record
        for part in path.split("."):
            if isinstance(x, dict) and part in x:
                x = x[part]
            elif isinstance(x, list) and part.isdigit() and int(part) < len(x):
                x = x[int(part)]
            else:
                x = None
                break
        if x is not None:
            return x
    return None


# -- formatting (fixed precision: the output must not depend on anything but the files) ---------------------------
def is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and x == x  # not NaN


def num(x: Any, digits: int = 1) -> str:
    return f"{x:.{digits}f}" if is_number(x) else MISSING


def pct(x: Any, digits: int = 2) -> str:
    """A fraction as a percentage."""
    return f"{100 * x:.{digits}f} %" if is_number(x) else MISSING


def count(x: Any) -> str:
    return str(int(x)) if is_number(x) else MISSING


def yes_no(x: Any) -> str:
    return MISSING if not isinstance(x, bool) else ("yes" if x else "no")


def text(x: Any) -> str:
    if x is None or x == "":
        return MISSING
    return str(x).replace("|", "\\|").replace("\n", " ")


def k_of_n(rate: Any, episodes: Any = None) -> str:
    """``{"k", "n", ...}`` (or a bare count ``k`` with ``episodes``) as ``k/n``."""
    if isinstance(rate, dict) and is_number(rate.get("k")) and is_number(rate.get("n")):
        return f"{int(rate['k'])}/{int(rate['n'])}"
    if is_number(rate) and is_number(episodes):
        return f"{int(rate)}/{int(episodes)}"
    return MISSING


def pair(a: str, b: str) -> str:
    return MISSING if a == MISSING and b == MISSING else f"{a} / {b}"


def short(path: str) -> str:
    """A record's path without the results folder and a trailing ``results.json``."""
    for folder in ("experiments/results/", "benchmarks/results/"):
        if path.startswith(folder):
            path = path[len(folder):]
    if path.endswith("/results.json"):
        path = path[: -len("/results.json")]
    return f"`{path}`"


def machine(record: dict[str, Any]) -> str:
    """The machine a record names: its ``machine`` object (CPU model, vector extension, cores; or the GPU), or the
    flat fields benchmarks write (``device``, ``cpu``, ``isa``, ``cpu_count``); "—" where it names none."""
    m = record.get("machine")
    if not isinstance(m, dict):  # some records keep it one level down (latency_model.json: policy.info.machine)
        m = next((get(v, "info.machine", "machine") for v in record.values()
                  if isinstance(get(v, "info.machine", "machine"), dict)), None)
    src = m if isinstance(m, dict) else record
    gpu = get(src, "gpu")
    device = get(src, "device")
    if gpu is None and isinstance(device, str) and device.lower() not in ("cpu", ""):
        gpu = device
    if gpu is not None:
        return text(gpu)
    cpu = get(src, "cpu", "cpu_model")
    isa = get(src, "isa", "vector_extension")
    cores = get(src, "cores", "cpu_count")
    platform = get(src, "platform", "device")
    if cpu is None and isa is None and cores is None and platform is None:
        return MISSING
    parts = [text(cpu) if cpu is not None else "CPU"]
    if isa is not None:
        parts.append(text(isa).upper())
    if is_number(cores):
        parts.append(f"{int(cores)} cores")
    return ", ".join(parts)


# -- tables -------------------------------------------------------------------------------------------------------
Column = tuple[str, Callable[[Any], str]]


def cell(fn: Callable[[Any], str], row: Any) -> str:
    """``fn(row)``, or "—" where the row lacks what it reads (a record of another schema)."""
    try:
        out = fn(row)
    except (KeyError, TypeError, IndexError, ValueError, AttributeError, ZeroDivisionError):
        return MISSING
    return MISSING if out is None or out == "" else str(out)


def table(columns: list[Column], rows: list[Any]) -> list[str]:
    lines = ["| " + " | ".join(h for h, _ in columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(cell(fn, r) for _, fn in columns) + " |" for r in rows]
    return lines


# -- what kind of record ------------------------------------------------------------------------------------------
SEARCHES = ("stability_boundary", "sparsity_target")


def kind(path: str, r: dict[str, Any]) -> str:
    if path.startswith("benchmarks/"):
        return "benchmark"
    if r.get("experiment") in SEARCHES or ("max_stable_sparsity" in r and "verification" in r):
        return "search"
    if r.get("experiment") == "table3":
        return "table3"
    if r.get("experiment") == "component_sensitivity":
        return "sensitivity"
    if "must_fail_certified" in r or "accepting_set" in r:
        return "validate"
    if "formats" in r:
        return "export"
    if "expected_optimal_return" in r:
        return "return_bound"
    if "controller" in r and ("return_mean" in r or "mean_reward" in r):
        return "evaluate"
    return "other"


# -- coefficient searches -----------------------------------------------------------------------------------------
def _kept(r):
    return get(r, "max_stable_sparsity", "sparsity")


def _gate(r):
    """The gate ``{"k", "n", ...}`` the stated claim rests on: the confirmation's, else (older schemas) the
    verification's; the oldest records keep only the fraction of the dense loop's certified episodes
    (``pruned_stable_on_certified`` of ``dense_certified_episodes``)."""
    gate = get(r, "confirmation.gate", "verification.gate", "verification.pruned.certified")
    frac, n = get(r, "verification.pruned_stable_on_certified"), get(r, "verification.dense_certified_episodes")
    if gate is None and is_number(frac) and is_number(n):
        return {"k": round(frac * n), "n": int(n)}
    return gate


def _margin(r, who):
    return get(r, f"margin.{who}.kick", f"verification.margin.{who}.kick")


SEARCH_SUMMARY: list[Column] = [
    ("record", lambda p_r: short(p_r[0])),
    ("experiment", lambda p_r: text(p_r[1].get("experiment"))),
    ("controller", lambda p_r: text(p_r[1].get("controller"))),
    ("seed", lambda p_r: count(p_r[1].get("seed"))),
    ("kept sparsity", lambda p_r: pct(_kept(p_r[1]))),
    ("stable", lambda p_r: yes_no(p_r[1].get("stable"))),
    ("confirmed", lambda p_r: k_of_n(_gate(p_r[1]))),
    ("lower bound", lambda p_r: pct(get(_gate(p_r[1]), "lower_bound"), 1)),
    ("stated confidence", lambda p_r: pct(p_r[1].get("stated_confidence"), 1)),
    ("return pruned / dense", lambda p_r: pair(num(get(p_r[1], "return_mean", "verification.return_mean")),
                                               num(get(p_r[1], "dense_return_mean",
                                                       "verification.dense_return_mean")))),
    ("machine", lambda p_r: machine(p_r[1])),
]

SEARCH_DETAIL: list[Column] = [
    ("record", lambda p_r: short(p_r[0])),
    ("criterion", lambda p_r: text(p_r[1].get("criterion"))),
    ("risk", lambda p_r: num(p_r[1].get("risk"), 2)),
    ("physical", lambda p_r: k_of_n(get(p_r[1], "verification.physical"))),
    ("lyapunov", lambda p_r: k_of_n(get(p_r[1], "verification.lyapunov"))),
    ("confirmation", lambda p_r: k_of_n(get(p_r[1], "confirmation.gate"))),
    ("boundary gate / physical / lyapunov", lambda p_r: MISSING if not isinstance(p_r[1].get("boundary"), dict) else
     " / ".join(pct(get(p_r[1], f"boundary.{t}")) for t in ("gate", "physical", "lyapunov"))),
    ("margin pruned / dense (rad/s)", lambda p_r: pair(num(_margin(p_r[1], "pruned"), 2),
                                                       num(_margin(p_r[1], "dense"), 2))),
    ("tests made", lambda p_r: count(get(p_r[1], "tests_made.tests"))),
    ("backed off", lambda p_r: yes_no(p_r[1].get("backed_off"))),
    ("curve points", lambda p_r: count(len(p_r[1]["boundary_curve"]))),
]

CURVE: list[Column] = [
    ("record", lambda row: short(row[0])),
    ("alpha", lambda row: num(row[1].get("alpha"), 3)),
    ("sparsity", lambda row: pct(row[1].get("sparsity"))),
    ("episodes", lambda row: count(row[1].get("episodes"))),
    ("gate", lambda row: k_of_n(row[1].get("gate"))),
    ("gate rate", lambda row: pct(get(row[1], "gate.rate", "certified_rate"), 1)),
    ("physical", lambda row: k_of_n(row[1].get("physical"))),
    ("lyapunov", lambda row: k_of_n(row[1].get("lyapunov"))),
    ("return", lambda row: num(row[1].get("return_mean"))),
]

# -- verdict validation -------------------------------------------------------------------------------------------
def _must_fail(r):
    m = r.get("must_fail_certified")
    if isinstance(m, dict):
        return ", ".join(f"{k} {count(m[k])}" for k in sorted(m))
    return count(m)


def _named(r, name):
    return next((c for c in r.get("controllers", []) if isinstance(c, dict) and c.get("name") == name), None)


VALIDATE: list[Column] = [
    ("record", lambda p_r: short(p_r[0])),
    ("seed", lambda p_r: count(p_r[1].get("seed"))),
    ("controllers", lambda p_r: count(len(p_r[1]["controllers"]))),
    ("dense policy certified", lambda p_r: k_of_n(_named(p_r[1], "policy")["certified"],
                                                  _named(p_r[1], "policy")["episodes"])),
    ("dense planner certified", lambda p_r: k_of_n(_named(p_r[1], "plan")["certified"],
                                                   _named(p_r[1], "plan")["episodes"])),
    ("must-fail certified", lambda p_r: _must_fail(p_r[1])),
    ("in-band states near upright", lambda p_r: pct(get(p_r[1], "accepting_set.inside_fraction"), 1)),
    ("machine", lambda p_r: machine(p_r[1])),
]

VALIDATE_ROWS: list[Column] = [
    ("record", lambda row: short(row[0])),
    ("controller", lambda row: text(row[1].get("name"))),
    ("must fail", lambda row: yes_no(row[1].get("must_fail"))),
    ("episodes", lambda row: count(row[1].get("episodes"))),
    ("certified", lambda row: k_of_n(row[1].get("certified"), row[1].get("episodes"))),
    ("physical", lambda row: k_of_n(row[1].get("physical"), row[1].get("episodes"))),
    ("lyapunov", lambda row: k_of_n(row[1].get("lyapunov"), row[1].get("episodes"))),
    ("settled (by angle)", lambda row: k_of_n(row[1].get("settled"), row[1].get("episodes"))),
    ("return", lambda row: num(row[1].get("return_mean"))),
]

# -- export -------------------------------------------------------------------------------------------------------
def _formats(r):
    return sorted(r["formats"]) if isinstance(r.get("formats"), dict) else []


def _step_parity(r):
    return "; ".join(f"{f} {get(r, f'formats.{f}.max_abs_difference'):.1e}" for f in _formats(r))


def _closed_loop(r):
    cl = r.get("closed_loop")
    if not isinstance(cl, dict):
        return MISSING
    parts = [f"JAX {count(get(cl, 'jax.certified'))}"]
    for f in sorted(get(cl, "formats") or {}):
        d = cl["formats"][f]
        parts.append(f"{f} {count(d.get('certified'))} (differs {count(d.get('verdict_differs'))}, return "
                     f"{pct(d.get('return_relative_difference'))})")
    return "; ".join(parts)


EXPORT: list[Column] = [
    ("record", lambda p_r: short(p_r[0])),
    ("controller", lambda p_r: text(p_r[1].get("controller"))),
    ("planner", lambda p_r: text(p_r[1].get("planner"))),
    ("sparsity", lambda p_r: pct(p_r[1].get("sparsity"))),
    ("formats", lambda p_r: ", ".join(_formats(p_r[1])) or MISSING),
    ("per-step max difference", lambda p_r: _step_parity(p_r[1])),
    ("closed-loop episodes", lambda p_r: count(get(p_r[1], "closed_loop.episodes"))),
    ("certified in the closed loop (verdicts differing, mean return off)", lambda p_r: _closed_loop(p_r[1])),
    ("machine", lambda p_r: machine(p_r[1])),
]

# -- evaluations, return bound ------------------------------------------------------------------------------------
EVALUATE: list[Column] = [
    ("record", lambda p_r: short(p_r[0])),
    ("controller", lambda p_r: text(p_r[1].get("controller"))),
    ("backend", lambda p_r: text(p_r[1].get("backend"))),
    ("integrator", lambda p_r: text(p_r[1].get("integrator"))),
    ("episodes", lambda p_r: count(p_r[1].get("episodes"))),
    ("seed", lambda p_r: count(p_r[1].get("seed"))),
    ("return", lambda p_r: f"{num(get(p_r[1], 'return_mean', 'mean_reward'))} ± "
                           f"{num(get(p_r[1], 'return_std', 'std_reward'))}"),
    ("machine", lambda p_r: machine(p_r[1])),
]

RETURN_BOUND: list[Column] = [
    ("record", lambda p_r: short(p_r[0])),
    ("integrator", lambda p_r: text(p_r[1].get("integrator"))),
    ("expected optimal return", lambda p_r: num(p_r[1].get("expected_optimal_return"))),
    ("from the bottom", lambda p_r: num(p_r[1].get("bottom_start_optimal_return"))),
    ("greedy controller in MJX (predicted)", lambda p_r: f"{num(get(p_r[1], 'realised.return_mean'))} "
                                                         f"({num(get(p_r[1], 'realised.predicted_mean'))})"),
    ("compared", lambda p_r: count(len(p_r[1]["comparisons"]))),
]

COMPARISONS: list[Column] = [
    ("record", lambda row: short(row[0])),
    ("compared", lambda row: text(row[1].get("label"))),
    ("controller", lambda row: text(row[1].get("controller"))),
    ("integrator", lambda row: text(row[1].get("integrator"))),
    ("episodes", lambda row: count(row[1].get("episodes"))),
    ("seed", lambda row: count(row[1].get("seed"))),
    ("return", lambda row: num(get(row[1], "return_mean", "mean_reward"))),
    ("optimal, same starts", lambda row: num(row[1].get("optimal_mean_same_starts"))),
    ("fraction", lambda row: pct(row[1].get("fraction_of_optimal"), 1)),
]

# -- Table 3, component sensitivity -------------------------------------------------------------------------------
TABLE3: list[Column] = [
    ("record", lambda row: short(row[0])),
    ("controller", lambda row: text(row[2].get("controller"))),
    ("row", lambda row: text(row[1].get("source"))),
    ("sparsity", lambda row: pct(row[1].get("sparsity"))),
    ("return", lambda row: num(row[1].get("return_mean"))),
    ("stable", lambda row: yes_no(row[1].get("stable"))),
]


def _sensitivity(r):
    groups: dict[tuple, list[str]] = {}
    for row in r.get("rows", []):
        key = (text(row.get("component")), text(row.get("compensation")))
        groups.setdefault(key, []).append(f"{num(row.get('coefficient'), 1)}: {num(row.get('return_mean'), 0)}")
    return groups


# -- benchmarks ---------------------------------------------------------------------------------------------------
def _list(x) -> list:
    return x if isinstance(x, list) else []


def _agent_speed(r):
    return (f"plan p50 {num(get(r, 'plan.latency_ms.p50'))} ms; policy p50 {num(get(r, 'policy.latency_us.p50'), 0)}"
            f" µs; training update {num(get(r, 'update.ms_per_update'))} ms")


def _compensation_speed(r):
    return (f"calibration {num(get(r, 'calibration.wall_s'))} s; population of "
            f"{count(get(r, 'population.candidates'))}: lstsq {num(get(r, 'population.lstsq_s'), 3)} s vs masked "
            f"{num(get(r, 'population.masked_s'), 3)} s")


def _env_throughput(r):
    return "agent-steps/s " + ", ".join(f"batch {count(x.get('batch'))}: {num(x.get('agent_steps_per_s'), 0)}"
                                        for x in _list(r.get("results")))


def _hidden_layer(r):
    return "; ".join(f"{text(x.get('impl'))} K={count(x.get('inputs'))} {text(x.get('matmul'))} "
                     f"{num(x.get('ms_median'), 2)} ms" for x in _list(r.get("results")))


def _latency(r):
    plan = get(r, "acceptance.plan") or {}
    head = (f"dense plan JAX p50 {num(plan.get('jax_p50_ms'))} ms = {num(plan.get('jax_over_floor'), 2)} × the FLOP "
            f"floor, {num(plan.get('jax_over_torch'), 2)} × PyTorch eager")
    speed = [f"{text(s.get('controller'))} {text(s.get('label'))}: {num(s.get('speedup_p50'), 2)} / "
             f"{num(s.get('flop_ratio'), 2)}" for s in _list(r.get("speedups")) if s.get("runtime") == "jax"]
    return head + ("; JAX speed-up / FLOP ratio of " + "; ".join(speed) if speed else "")


def _latency_model(r):
    return f"{count(len(_list(r.get('rows'))))} groups profiled"


def _lyapunov_speed(r):
    return "; ".join(f"{text(x.get('mode'))} P={count(x.get('population'))}: {num(x.get('agent_steps_per_s'), 0)} "
                     "agent-steps/s" for x in _list(r.get("closed_loop")))


def _math_accuracy(r):
    fns = r.get("functions") or {}
    return "; ".join(f"{name}: " + ", ".join(f"{rt} {num(get(fns[name], f'{rt}.max_ulp'), 1)}"
                                             for rt in sorted(k for k in fns[name] if k != "range"))
                     for name in sorted(fns)) + " (largest error, ulp)"


def _plan_breakdown(r):
    parts = r.get("parts_ms") or {}
    return ", ".join(f"{k} {num(parts[k])} ms" for k in sorted(parts))


def _search_throughput(r):
    rows = []
    for x in _list(r.get("rows")):
        rate = (f"{num(x['controller_episodes_per_min'], 0)} controller-episodes/min"
                if is_number(x.get("controller_episodes_per_min"))
                else f"{num(x.get('controller_steps_per_s'), 0)} controller-steps/s")
        label = f"P={count(x.get('population'))}" + (f" {x['matmul']}" if x.get("matmul") else "")
        rows.append(f"{label}: {num(x.get('generation_s_median'))} s/generation, {rate}")
    keeps = get(r, "verdict_check.keeps_verdicts")
    if isinstance(keeps, bool):
        rows.append(f"16-bit keeps the verdicts: {yes_no(keeps)}")
    return "; ".join(rows)


def _torch_reference(r):
    return (f"PyTorch eager: plan p50 {num(get(r, 'plan_latency_ms.p50'))} ms, policy p50 "
            f"{num(get(r, 'policy_latency_us.p50'), 0)} µs")


def _update_speed(r):
    return f"{num(get(r, 'update_many.default.wall_s_per_update'), 2)} s per update (wall)"


def _gpu_profile(r):
    return f"{num(r.get('generation_s'))} s per generation"


HEADLINES: dict[str, Callable[[dict], str]] = {
    "agent_speed": _agent_speed, "compensation_speed": _compensation_speed, "env_throughput": _env_throughput,
    "gpu_profile": _gpu_profile, "hidden_layer": _hidden_layer, "latency": _latency,
    "latency --profile-groups": _latency_model, "lyapunov_speed": _lyapunov_speed, "math_accuracy": _math_accuracy,
    "plan_breakdown": _plan_breakdown, "search_throughput": _search_throughput, "torch_reference": _torch_reference,
    "update_speed": _update_speed,
}


def _headline(r):
    fn = HEADLINES.get(r.get("benchmark"))
    if fn is None:  # a record without a benchmark name: its generation time if it has one
        return _gpu_profile(r) if is_number(r.get("generation_s")) else MISSING
    return fn(r)


BENCHMARK: list[Column] = [
    ("record", lambda p_r: short(p_r[0])),
    ("benchmark", lambda p_r: text(p_r[1].get("benchmark"))),
    ("machine", lambda p_r: machine(p_r[1])),
    ("headline", lambda p_r: _headline(p_r[1])),
]


# -- the documents ------------------------------------------------------------------------------------------------
def summary_table(records: list[Record]) -> str:
    """The README's table: every coefficient search's headline."""
    rows = [(p, r) for p, r in records if kind(p, r) == "search"]
    return "\n".join(table(SEARCH_SUMMARY, rows)) + "\n"


def results_markdown(records: list[Record]) -> str:
    """``docs/results.md``."""
    by: dict[str, list[Record]] = {}
    for p, r in records:
        by.setdefault(kind(p, r), []).append((p, r))
    out = [
        "# Results",
        "",
        f"Generated by `{COMMAND}` from the committed `experiments/results/**/results.json` and "
        "`benchmarks/results/**/*.json`: do not edit by hand, rerun it. \"—\" marks a field the record does not "
        "have (records of older schemas lack the newer fields). The command behind each record is in "
        "[reproduce.md](reproduce.md); what the fields mean is in [verdict.md](verdict.md) and "
        "[search.md](search.md). Numbers compare only between records of one machine.",
        "",
    ]

    def section(title: str, intro: str, lines: list[str]):
        out.extend([f"## {title}", "", intro, "", *lines, ""])

    searches = by.get("search", [])
    if searches:
        section("Coefficient searches", "Experiment I (`sparsity_target`) and II (`stability_boundary`): the kept "
                "controller, its verification on fresh episodes (passes of the gate — of the certificate in records "
                "of older schemas — with the one-sided 95 % lower bound) and the confidence the run states.",
                table(SEARCH_SUMMARY, searches))
        section("Coefficient searches: verdict parts", "Each part's verification, the confirmation on untouched "
                "starts, the sparsest point each test accepted, the disturbance margin and what the search tested.",
                table(SEARCH_DETAIL, searches))
        curve = [(p, row) for p, r in searches for row in _list(r.get("boundary_curve")) if isinstance(row, dict)]
        section("Boundary curves", "The segment from the dense loop (alpha 0) toward the search's best candidate; "
                "records of the older schema report the certified rate only.", table(CURVE, curve))
    validates = by.get("validate", [])
    if validates:
        section("Verdict validation", "`experiments.lyapunov_validate`: the dense loops and the must-fail "
                "controllers on fresh verdict episodes.", table(VALIDATE, validates))
        rows = [(p, c) for p, r in validates for c in _list(r.get("controllers")) if isinstance(c, dict)]
        section("Verdict validation: every controller", "Certified (the gate), each part where the record has "
                "them, and the angle-only settled count of the older schema.", table(VALIDATE_ROWS, rows))
    exports = by.get("export", [])
    if exports:
        section("Export", "`experiments.export`: the controller's step in each format against JAX, per step and "
                "as the controller of the env on fresh verdict episodes.", table(EXPORT, exports))
    tables = by.get("table3", [])
    if tables:
        rows = [(p, row, r) for p, r in tables for row in _list(r.get("table")) if isinstance(row, dict)]
        section("Table 3", "`experiments.table3`: uniform sparsity levels (and searched controllers) under the "
                "planner.", table(TABLE3, rows))
    sens = by.get("sensitivity", [])
    if sens:
        lines = ["| record | component | compensation | coefficient: return |", "|---|---|---|---|"]
        for p, r in sens:
            for (component, compensation), cells in sorted(_sensitivity(r).items()):
                lines.append(f"| {short(p)} | {component} | {compensation} | {', '.join(cells)} |")
        section("Component sensitivity", "`experiments.component_sensitivity`: one component pruned alone, the "
                "return at each coefficient.", lines)
    evals = by.get("evaluate", [])
    if evals:
        section("Evaluations", "`experiments.evaluate`: mean ± std episode return.", table(EVALUATE, evals))
    bounds = by.get("return_bound", [])
    if bounds:
        section("Return bound", "`experiments.return_bound`: the optimal return by dynamic programming on the true "
                "state.", table(RETURN_BOUND, bounds))
        rows = [(p, c) for p, r in bounds for c in _list(r.get("comparisons")) if isinstance(c, dict)]
        section("Return bound: compared controllers", "Each compared evaluation against the optimal controller "
                "on the same starts.", table(COMPARISONS, rows))
    others = by.get("other", [])
    if others:
        section("Other records", "Experiment records of no kind above.",
                table([("record", lambda p_r: short(p_r[0])), ("fields", lambda p_r: count(len(p_r[1])))], others))
    benches = by.get("benchmark", [])
    if benches:
        section("Benchmarks", "`benchmarks.*`: each record's headline numbers (the full tables are in the JSON).",
                table(BENCHMARK, benches))
    return "\n".join(out).rstrip("\n") + "\n"


def with_summary(readme: str, summary: str) -> str:
    """``readme`` with ``summary`` between the markers (each on a line of its own); ``ValueError`` without them."""
    begin, end = readme.find(BEGIN), readme.find(END)
    if begin < 0 or end < 0 or end < begin:
        raise ValueError(f"{README} has no '{BEGIN}' ... '{END}' section for the results table")
    head = readme[: begin + len(BEGIN)]
    return head + "\n" + summary + readme[end:]


def generate(root: Path = ROOT) -> dict[Path, str]:
    """What the committed files must hold: ``{path relative to root: text}`` for ``docs/results.md`` and the
    README."""
    records = load_records(root)
    readme = (root / README).read_text(encoding="utf-8")
    return {RESULTS_MD: results_markdown(records), README: with_summary(readme, summary_table(records))}


def stale(root: Path = ROOT) -> list[Path]:
    """The generated files whose committed text differs from a fresh generation."""
    out = []
    for rel, content in generate(root).items():
        path = root / rel
        if not path.is_file() or path.read_text(encoding="utf-8") != content:
            out.append(rel)
    return out


def write(root: Path = ROOT) -> list[Path]:
    """Rewrite the generated files that differ (each atomically); returns them."""
    changed = []
    for rel, content in generate(root).items():
        path = root / rel
        if not path.is_file() or path.read_text(encoding="utf-8") != content:
            atomic_write_text(path, content)
            changed.append(rel)
    return changed


# -- the command --------------------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    from experiments import cli  # imported here: it loads the env, which the library functions above do not need

    p = cli.parser(COMMAND, __doc__)
    p.add_argument("--check", action="store_true",
                   help="write nothing; exit 1 if docs/results.md or the README's table differs from a fresh "
                        "generation")
    return p


def run(args, root: Path = ROOT) -> list[Path]:
    """``--check``: exit 1 (one ``error: ...`` line) if a generated file is stale; else rewrite the stale ones."""
    if args.check:
        bad = stale(root)
        if bad:
            names = " and ".join(p.as_posix() for p in bad)
            print(f"error: {names} differ{'s' if len(bad) == 1 else ''} from what the committed results files "
                  f"generate; run {COMMAND} and commit the result", file=sys.stderr, flush=True)
            raise SystemExit(1)
        print(f"{RESULTS_MD.as_posix()} and the {README} table match the committed results files")
        return []
    changed = write(root)
    print(f"wrote {', '.join(p.as_posix() for p in changed)}" if changed else
          f"{RESULTS_MD.as_posix()} and the {README} table are up to date")
    return changed


def main(argv: list[str] | None = None):
    """Parse ``argv`` and run; bad input exits with ``error: ...`` (status 2), a stale ``--check`` with status 1."""
    from experiments import cli

    args = build_parser().parse_args(argv)
    try:
        return run(args)
    except (ValueError, OSError) as e:
        raise cli.fail(str(e)) from None


if __name__ == "__main__":
    main()
