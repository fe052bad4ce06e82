"""Export a JAX function of arrays to three deployment formats and run each without JAX's tracing.

    exported = export_stablehlo(fn, *example_args)      # jax.export: serialised StableHLO (+ its MLIR text)
    onnx_bytes = export_onnx(fn, *example_args)         # jax2onnx → onnxruntime (PRNG made explicit, prng.py)
    vmfb = compile_iree(exported, target=IreeTarget.host())   # iree-base-compiler, llvm-cpu → iree-base-runtime
    run = load_runtime("onnxruntime", onnx_bytes, threads=2); outputs = run(*numpy_inputs)

``fn`` takes and returns arrays (a tuple for several outputs); its weights are closed over, so every artifact is
self-contained. Runners take numpy arrays and return a list of numpy arrays, so a control loop needs nothing else.
A format that cannot express an operation raises ``UnsupportedOpError`` naming it; a missing optional package
raises ``ImportError`` naming the ``[deploy]`` extra.

IREE's targets are LLVM's: ``IreeTarget`` holds the triple, CPU and features, so the same StableHLO compiles for
this host, an aarch64 board or (with the static-library output) a bare-metal MCU; see the README's Deploy section.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import re
from collections.abc import Callable, Sequence
from pathlib import Path

import jax
import numpy as np

from compact_jax.deploy.prng import explicit_threefry
from compact_jax.io import display_path
from compact_jax.tdmpc.checkpoint import default_checkpoint_path, load_agent
from compact_jax.tdmpc.model import abstract_params, count_params

RUNTIMES = ("jax", "onnxruntime", "iree")
FORMAT_RUNTIMES = {"stablehlo": "jax", "onnx": "onnxruntime", "iree": "iree"}  # the runtime that runs each format
ONNX_OPSET = 26  # BitCast (bits → float in jax.random's uniform sampler) exists from opset 26


class UnsupportedOpError(ValueError):
    """A deployment format cannot express an operation of the function (``fmt``: the format, ``op``: the op)."""

    def __init__(self, fmt: str, op: str, detail: str = ""):
        self.fmt, self.op = fmt, op
        super().__init__(f"{fmt} cannot express the operation {op}" + (f" ({detail})" if detail else ""))


def _require(module: str, package: str):
    try:
        return __import__(module, fromlist=["_"])
    except ImportError as e:
        raise ImportError(f"{package} is not installed: pip install 'compact_jax[deploy]'") from e


def _specs(args: Sequence) -> list[jax.ShapeDtypeStruct]:
    return [jax.ShapeDtypeStruct(np.shape(a), np.asarray(a).dtype) for a in args]


def _as_list(out) -> list:
    return list(out) if isinstance(out, (tuple, list)) else [out]


# -- StableHLO ---------------------------------------------------------------------------------------------------
def export_stablehlo(fn: Callable, *example_args) -> jax.export.Exported:
    """``jax.export`` of ``jit(fn)`` at the example arguments' shapes and dtypes (CPU); ``.serialize()`` gives the
    bytes to save, ``.mlir_module()`` the StableHLO text IREE compiles."""
    try:
        return jax.export.export(jax.jit(fn), platforms=("cpu",))(*_specs(example_args))
    except NotImplementedError as e:  # e.g. host callbacks
        raise UnsupportedOpError("StableHLO (jax.export)", _first_quoted(str(e)) or "?", str(e)) from e


def _first_quoted(text: str) -> str | None:
    m = re.search(r"'([^']+)'", text)
    return m.group(1) if m else None


# -- ONNX --------------------------------------------------------------------------------------------------------
@contextlib.contextmanager
def _quiet(*names: str):
    """Silence chatty loggers (jax2onnx reports every optional plugin it cannot import)."""
    loggers = [logging.getLogger(n) for n in names]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.ERROR)
    try:
        yield
    finally:
        for lg, level in zip(loggers, levels):
            lg.setLevel(level)


def export_onnx(fn: Callable, *example_args, input_names: Sequence[str] | None = None,
                output_names: Sequence[str] | None = None) -> bytes:
    """The ONNX model (opset ``ONNX_OPSET``) of ``fn`` at the example arguments' shapes, as bytes.

    JAX's PRNG is spelled out as Threefry arithmetic first (``prng.explicit_threefry``), so the graph draws the
    numbers JAX draws; jax2onnx alone would map them to ONNX's own random operators.
    """
    specs = _specs(example_args)
    explicit = explicit_threefry(fn, *specs)  # traced here: jax2onnx patches jax.random while it converts
    with _quiet("jax2onnx", "onnx_ir"):
        jax2onnx = _require("jax2onnx", "jax2onnx")
        try:
            model = jax2onnx.to_onnx(explicit, specs, opset=ONNX_OPSET,
                                     model_name="controller", input_names=input_names, output_names=output_names)
        except NotImplementedError as e:
            m = re.search(r"primitive '([^']+)'", str(e))
            raise UnsupportedOpError("ONNX (jax2onnx)", m.group(1) if m else "?", str(e)) from e
    return model.SerializeToString()


# -- IREE --------------------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class IreeTarget:
    """An LLVM CPU target for IREE's ``llvm-cpu`` backend (``--iree-llvmcpu-*`` flags).

    ``triple``: LLVM target triple (``""``: the host's); ``cpu``: LLVM CPU name (``"host"``: this machine's);
    ``features``: LLVM feature string (``""``: the CPU's defaults); ``static_library``: also write the kernels as a
    static object + header at this path (bare-metal builds link it instead of loading an ELF). Data tiling (packed
    matmul operands) is on: it doubled IREE's single-thread rate on the planner's 537 × 512 × 512 products here
    (53 → 101 GFLOP/s, measured as thread CPU time on the 2-core AVX-512 box).
    """

    triple: str = ""
    cpu: str = "host"
    features: str = ""
    static_library: str = ""

    @classmethod
    def host(cls) -> "IreeTarget":
        """This machine (what the benchmarks and parity checks run)."""
        return cls()

    @classmethod
    def raspberry_pi_5(cls) -> "IreeTarget":
        """Raspberry Pi 5: Cortex-A76, aarch64 Linux (compiles here; not run)."""
        return cls(triple="aarch64-unknown-linux-gnu", cpu="cortex-a76")

    @classmethod
    def raspberry_pi_4(cls) -> "IreeTarget":
        """Raspberry Pi 4: Cortex-A72, aarch64 Linux (compiles here; not run)."""
        return cls(triple="aarch64-unknown-linux-gnu", cpu="cortex-a72")

    @classmethod
    def jetson_orin_nano(cls) -> "IreeTarget":
        """Jetson Orin Nano's CPU: Cortex-A78AE, aarch64 Linux (compiles here; not run)."""
        return cls(triple="aarch64-unknown-linux-gnu", cpu="cortex-a78ae")

    def flags(self) -> list[str]:
        out = [f"--iree-llvmcpu-target-cpu={self.cpu}", "--iree-opt-data-tiling"]
        if self.triple:
            out.append(f"--iree-llvmcpu-target-triple={self.triple}")
        if self.features:
            out.append(f"--iree-llvmcpu-target-cpu-features={self.features}")
        if self.static_library:
            out += ["--iree-llvmcpu-link-embedded=false", "--iree-llvmcpu-link-static",
                    f"--iree-llvmcpu-static-library-output-path={self.static_library}"]
        return out


def compile_iree(exported: jax.export.Exported, target: IreeTarget | None = None,
                 extra_flags: Sequence[str] = ()) -> bytes:
    """The IREE VM flatbuffer (``.vmfb``) of an exported function for ``target`` (default: this host's CPU)."""
    compiler = _require("iree.compiler", "iree-base-compiler")
    target = IreeTarget.host() if target is None else target
    try:
        return compiler.compile_str(exported.mlir_module(), target_backends=["llvm-cpu"], input_type="stablehlo",
                                    extra_args=[*target.flags(), *extra_flags])
    except compiler.CompilerToolError as e:
        m = re.search(r"failed to legalize operation '([^']+)'", str(e))
        op = m.group(1) if m else "?"
        if op == "stablehlo.custom_call":
            target_name = re.search(r'call_target_name = "([^"]+)"', str(e))
            op += f" ({target_name.group(1)})" if target_name else ""
        first = next((line for line in str(e).splitlines() if "error:" in line), str(e).splitlines()[0])
        raise UnsupportedOpError("IREE (llvm-cpu)", op, first.split("error:", 1)[-1].strip()[:300]) from e


# -- runners -----------------------------------------------------------------------------------------------------
class JaxRunner:
    """``jit(fn)`` (or a deserialised ``jax.export`` artifact's ``call``), numpy in → numpy out."""

    name = "jax"

    def __init__(self, fn: Callable):
        self._fn = jax.jit(fn)

    def __call__(self, *inputs) -> list[np.ndarray]:
        return [np.asarray(x) for x in _as_list(self._fn(*inputs))]


class OnnxRunner:
    """An onnxruntime CPU session of an ONNX model (bytes or path) with ``threads`` intra-op threads."""

    name = "onnxruntime"

    def __init__(self, model: bytes | str, threads: int = 1):
        ort = _require("onnxruntime", "onnxruntime")
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        options.log_severity_level = 3  # errors only (it warns about every unused initializer)
        try:
            self._session = ort.InferenceSession(model, options, providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own exception types for graphs it cannot run
            m = re.search(r"(?:No Op registered for|Could not find an implementation for) (\w+)", str(e))
            raise UnsupportedOpError("onnxruntime", m.group(1) if m else "?", str(e)[:300]) from e
        self._names = [i.name for i in self._session.get_inputs()]

    def __call__(self, *inputs) -> list[np.ndarray]:
        return self._session.run(None, {n: np.asarray(x) for n, x in zip(self._names, inputs)})


class IreeRunner:
    """An IREE VM module (``.vmfb`` bytes) on the ``local-task`` CPU driver with ``threads`` workers
    (``local-sync``, inline, for one thread)."""

    name = "iree"

    def __init__(self, vmfb: bytes, threads: int = 1, function: str = "main"):
        runtime = _require("iree.runtime", "iree-base-runtime")
        if threads > 1:
            runtime.flags.parse_flags(f"--task_topology_max_group_count={threads}")
        ctx = runtime.SystemContext(config=runtime.Config("local-task" if threads > 1 else "local-sync"))
        module = runtime.VmModule.copy_buffer(ctx.instance, vmfb)
        ctx.add_vm_module(module)
        self._fn = ctx.modules[module.name][function]

    def __call__(self, *inputs) -> list[np.ndarray]:
        return [np.asarray(x) for x in _as_list(self._fn(*(np.asarray(x) for x in inputs)))]


def load_runtime(name: str, artifact, threads: int = 1):
    """A runner for ``name`` in ``RUNTIMES``: ``artifact`` is the function (jax), ONNX bytes or a ``.vmfb``."""
    if name == "jax":
        return JaxRunner(artifact)
    if name == "onnxruntime":
        return OnnxRunner(artifact, threads)
    if name == "iree":
        return IreeRunner(artifact, threads)
    raise ValueError(f"unknown runtime {name!r}; choose from {RUNTIMES}")


def missing_runtimes(names: Sequence[str]) -> list[str]:
    """The packages (of ``[deploy]``) that ``names`` need and this environment lacks."""
    need = {"onnxruntime": [("jax2onnx", "jax2onnx"), ("onnxruntime", "onnxruntime")],
            "iree": [("iree.compiler", "iree-base-compiler"), ("iree.runtime", "iree-base-runtime")]}
    missing = []
    for n in names:
        for module, package in need.get(n, []):
            try:
                __import__(module)
            except ImportError:
                missing.append(package)
    return missing


# -- what a deployment report names ------------------------------------------------------------------------------
def load_controller_model(model: str | os.PathLike | None):
    """``(cfg, params, info)`` of the agent checkpoint at ``model`` (dense or pruned; default: the shipped agent).

    ``info``: ``{"model", "params", "dense_params", "sparsity"}``; sparsity is removed parameters over the dense
    architecture's (COM-PACT's definition).
    """
    path = default_checkpoint_path() if model is None else Path(model)
    cfg, params = load_agent(path)
    dense_params = count_params(abstract_params(cfg.model.with_widths({})))
    n = count_params(params)
    info = {"model": display_path(path), "params": n, "dense_params": dense_params,
            "sparsity": 1.0 - n / dense_params}
    return cfg, params, info


def package_versions(packages=("jax", "jaxlib", "jax2onnx", "onnxruntime", "iree-base-compiler",
                                "iree-base-runtime", "torch")) -> dict[str, str | None]:
    """The installed version of each package (``None`` when absent), for results files."""
    from importlib import metadata

    out = {}
    for pkg in packages:
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = None
    return out
