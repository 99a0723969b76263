"""The machine a process computes on, and the kernels it chose: what a run's numbers depend on
besides its code, config and seed.

Why: the same seed and code give byte-identical weights only where the floating-point kernels
are the same. OpenBLAS (numpy's BLAS, a DYNAMIC_ARCH build) picks its GEMM kernels by CPU when
it loads (``SkylakeX`` on an AVX-512 Xeon, ``Haswell`` or ``Zen`` on an AVX2 machine), and numpy
dispatches its own SIMD loops by CPU too. So every run records, from its learner process (whose
kernels make the weights), what :func:`describe` returns:

==============  ===============================================================================
key             what
==============  ===============================================================================
cpu             vendor, model name, family/model/stepping, logical CPUs, the SIMD flags of
                ``/proc/cpuinfo`` (SIMD_FLAGS that it has), a digest of the full flag list
blas            the OpenBLAS library loaded in this process (file name), the kernel set it chose
                (``corename``), its build ``config`` and thread count, read with ctypes; plus
                numpy's build record of its BLAS (``build``)
numpy           version, SIMD baseline, the dispatch targets of the build, those active here
                (``simd``; a target disabled by NPY_DISABLE_CPU_FEATURES is not active)
torch           version; where this process loaded torch, its CPU capability (the kernel set
                ATen dispatches to), BLAS and threads, else ``loaded: false`` (a numpy-dqn
                learner never loads torch, so its kernels made none of the numbers)
env             each of ENV_VARS as found (None: not set)
pinned          the variables this run set to pin kernels (``pin_kernels``), else []
python          the interpreter's version and the platform string
==============  ===============================================================================

Every piece that cannot be read (no ``/proc``, another BLAS, a symbol missing) is None: a
description never stops a run. :func:`kernel_set` is the part that must match for two runs of
the same seed to give the same bytes.

:func:`pin_kernels` is the opt-in that makes more numbers travel: the variables that pin one
AVX2 kernel set (OpenBLAS ``Haswell``; numpy's AVX-512 targets off; torch's MKL and ATen on
their AVX2 paths, ``MKL_CBWR=AVX2``, ``ATEN_CPU_CAPABILITY=avx2``) for the processes a run
starts, only for those the environment leaves unset. A machine that sets OPENBLAS_CORETYPE (or
the numpy mask) does so for a reason (older OpenBLAS builds compute wrong results or crash on
some processors): its value stands. Both variables are read only when a process loads the
library, so they work only in children.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import sys
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

KERNEL_VARS = ("OPENBLAS_CORETYPE", "NPY_DISABLE_CPU_FEATURES", "MKL_CBWR", "ATEN_CPU_CAPABILITY")
"""The variables that choose the kernels (read when the library loads): numpy's OpenBLAS and
SIMD targets, torch's MKL (its GEMMs) and ATen's vectorised kernels."""
ENV_VARS = (*KERNEL_VARS, "NPY_ENABLE_CPU_FEATURES", "OPENBLAS_L2_SIZE", "OPENBLAS_NUM_THREADS",
            "OMP_NUM_THREADS", "MKL_NUM_THREADS")
"""Recorded as found: the kernel choice, the thread counts, MKL's and ATen's overrides."""
PINNED_VAR = "TRL_PINNED_KERNELS"  # names the KERNEL_VARS that pin_kernels set, comma-separated
PORTABLE_CORE = "Haswell"  # OpenBLAS's AVX2+FMA kernel set, which every x86-64-v3 CPU runs
SIMD_FLAGS = ("sse4_2", "avx", "avx2", "fma", "f16c", "avx512f", "avx512dq", "avx512cd",
              "avx512bw", "avx512vl", "avx512_vnni", "avx512_bf16", "avx512_fp16", "avx_vnni",
              "amx_tile", "amx_bf16", "amx_int8", "neon", "asimd", "sve")
"""The ``/proc/cpuinfo`` flags that name SIMD instruction sets kernels are chosen by."""
BLAS_FUNCTIONS = ("get_corename", "get_config", "get_num_threads")
_PREFIXES = ("openblas_", "scipy_openblas_")  # scipy-openblas renames every symbol
_SUFFIXES = ("", "64_", "_64")  # ILP64 builds add one of these


def _safe(part: Callable[[], Any]) -> Any:
    """``part()``, or None where it fails: a missing piece is recorded as unknown."""
    try:
        return part()
    except Exception:  # noqa: BLE001 (any failure means "could not be read")
        return None


# ------------------------------------------------------------------------------- the pieces
def cpu(cpuinfo: Path = Path("/proc/cpuinfo")) -> dict[str, Any]:
    """The first processor's entry of ``cpuinfo``; the platform's word where it is missing."""
    fields: dict[str, str] = {}
    try:
        for line in cpuinfo.read_text(errors="replace").splitlines():
            if not line.strip():
                if fields:
                    break  # the first processor is enough: they are alike
                continue
            key, _, value = line.partition(":")
            fields.setdefault(key.strip(), value.strip())
    except OSError:
        pass
    flags = (fields.get("flags") or fields.get("Features") or "").split()
    return {"vendor": fields.get("vendor_id") or fields.get("CPU implementer"),
            "model_name": fields.get("model name") or platform.processor() or None,
            "family": fields.get("cpu family"), "model": fields.get("model"),
            "stepping": fields.get("stepping"), "machine": platform.machine() or None,
            "logical_cpus": os.cpu_count(),
            "simd_flags": [f for f in SIMD_FLAGS if f in flags] if flags else None,
            "flags_sha256": hashlib.sha256(" ".join(sorted(flags)).encode()).hexdigest()[:16]
            if flags else None}


def loaded_libraries(word: str, maps: Path = Path("/proc/self/maps")) -> list[str]:
    """Paths of the shared libraries mapped into this process whose file name holds ``word``."""
    try:
        lines = maps.read_text().splitlines()
    except OSError:
        return []
    found: list[str] = []
    for line in lines:
        path = line.split(maxsplit=5)[5] if len(line.split(maxsplit=5)) == 6 else ""
        if word in Path(path).name.lower() and ".so" in path and path not in found:
            found.append(path)
    return found


def blas_call(library: Any, function: str) -> Any:
    """``openblas_FUNCTION()`` of ``library`` under whichever prefix and suffix it exports."""
    for prefix in _PREFIXES:
        for suffix in _SUFFIXES:
            symbol = getattr(library, f"{prefix}{function}{suffix}", None)
            if symbol is None:
                continue
            symbol.restype = ctypes.c_int if function.endswith("threads") else ctypes.c_char_p
            value = symbol()
            return value.decode(errors="replace").strip() if isinstance(value, bytes) else value
    return None


def blas(libraries: list[str] | None = None) -> dict[str, Any]:
    """The OpenBLAS this process loaded (numpy's, once numpy is imported) and what it chose."""
    import numpy as np  # loads numpy's BLAS, whose kernels are the ones to name

    paths = loaded_libraries("openblas") if libraries is None else libraries
    found: dict[str, Any] = {"library": None, **{f[4:]: None for f in BLAS_FUNCTIONS}}
    for path in paths:
        library = _safe(lambda: ctypes.CDLL(path))  # already mapped: the same handle
        values = {f[4:]: _safe(lambda: blas_call(library, f)) for f in BLAS_FUNCTIONS} \
            if library is not None else {}
        if values.get("corename"):
            found = {"library": Path(path).name, **values}
            break
    build = _safe(lambda: np.__config__.CONFIG["Build Dependencies"]["blas"])
    found["build"] = {k: build.get(k) for k in ("name", "version", "openblas configuration")} \
        if isinstance(build, dict) else None
    return found


def _multiarray() -> Any:
    try:
        from numpy._core import _multiarray_umath as umath  # numpy 2
    except ImportError:
        from numpy.core import _multiarray_umath as umath  # type: ignore[no-redef] # numpy 1
    return umath


def numpy_simd() -> dict[str, Any]:
    """numpy's version, SIMD baseline, dispatch targets, and the targets active here."""
    import numpy as np

    umath = _safe(_multiarray)
    features = getattr(umath, "__cpu_features__", None)
    dispatch = list(getattr(umath, "__cpu_dispatch__", []) or []) if umath else None
    return {"version": np.__version__,
            "baseline": list(getattr(umath, "__cpu_baseline__", []) or []) if umath else None,
            "dispatch": dispatch,
            "simd": [t for t in dispatch if features.get(t)]
            if dispatch is not None and isinstance(features, dict) else None}


def torch_info() -> dict[str, Any]:
    """torch's version, and its kernels where this process has loaded it (never loads it)."""
    from importlib import metadata

    torch = sys.modules.get("torch")
    if torch is None:
        return {"version": _safe(lambda: metadata.version("torch")), "loaded": False}
    show = _safe(lambda: torch.__config__.show()) or ""
    blas_info = next((part.split("BLAS_INFO=", 1)[1].strip() for part in
                      show.replace("\n", ",").split(",") if "BLAS_INFO=" in part), None)
    return {"version": getattr(torch, "__version__", None), "loaded": True,
            "cpu_capability": _safe(lambda: torch.backends.cpu.get_cpu_capability()),
            "blas": blas_info, "threads": _safe(torch.get_num_threads)}


def describe(environ: Mapping[str, str] | None = None) -> dict[str, Any]:
    """This process's machine and kernels (the table above); None for what cannot be read."""
    environ = os.environ if environ is None else environ
    pinned = environ.get(PINNED_VAR, "")
    return {"cpu": _safe(cpu), "blas": _safe(blas), "numpy": _safe(numpy_simd),
            "torch": _safe(torch_info), "env": {k: environ.get(k) for k in ENV_VARS},
            "pinned": [v for v in pinned.split(",") if v],
            "python": {"version": platform.python_version(),
                       "platform": _safe(platform.platform)}}


def _part(description: Mapping[str, Any], key: str) -> Mapping[str, Any]:
    """``description[key]`` where it is a mapping, else {} (a record read from a file)."""
    value = description.get(key) if isinstance(description, Mapping) else None
    return value if isinstance(value, Mapping) else {}


def kernel_set(description: Mapping[str, Any]) -> dict[str, Any]:
    """What must match for the same seed to give the same bytes: OpenBLAS's kernel set, its
    thread count (Haswell's kernels split a GEMM's sums by thread: 1 and 2 threads differ on the
    rays update; launch.py sets 1) and numpy's active SIMD targets (None where unknown)."""
    simd = _part(description, "numpy").get("simd")
    return {"blas_corename": _part(description, "blas").get("corename"),
            "blas_threads": _part(description, "blas").get("num_threads"),
            "numpy_simd": list(simd) if isinstance(simd, list) else None}


def summary_line(description: Mapping[str, Any]) -> str:
    """One line for a report: the CPU, the kernel set, numpy's SIMD level."""
    cpu_part = _part(description, "cpu")
    kernels = kernel_set(description)
    simd = kernels["numpy_simd"]
    pinned = description.get("pinned") if isinstance(description, Mapping) else None
    pinned = [str(v) for v in pinned] if isinstance(pinned, list) else []
    return (f"{cpu_part.get('model_name') or 'an unknown CPU'} ({cpu_part.get('vendor') or '?'}), "
            f"OpenBLAS kernels {kernels['blas_corename'] or 'unknown'}, numpy SIMD "
            f"{simd[-1] if simd else 'baseline only' if simd == [] else 'unknown'}"
            + (f", pinned by the run: {', '.join(pinned)}" if pinned else ""))


# ------------------------------------------------------------------------------- pinning
def pin_kernels(environ: Mapping[str, str] | None = None,
                description: Mapping[str, Any] | None = None) -> dict[str, str]:
    """The variables to add to a child's environment to pin one AVX2 kernel set: OpenBLAS's
    PORTABLE_CORE and numpy's AVX-512 dispatch targets off, each only where ``environ`` does not
    set it, plus PINNED_VAR naming what was set ({} when nothing is). Nothing on a CPU without
    AVX2 and FMA (Haswell kernels would not run there). The numpy mask holds only targets this
    numpy dispatches and this CPU runs: naming a baseline feature would stop numpy's import."""
    environ = os.environ if environ is None else environ
    description = describe(environ) if description is None else description
    flags = (description.get("cpu") or {}).get("simd_flags") or []
    if not {"avx2", "fma"} <= set(flags):
        return {}
    add: dict[str, str] = {}
    if "OPENBLAS_CORETYPE" not in environ:
        add["OPENBLAS_CORETYPE"] = PORTABLE_CORE
    simd = (description.get("numpy") or {}).get("simd") or []
    wide = [t for t in simd if "AVX512" in t or t == "X86_V4"]
    if "NPY_DISABLE_CPU_FEATURES" not in environ and wide:
        add["NPY_DISABLE_CPU_FEATURES"] = " ".join(wide)
    # torch: MKL's AVX2 code path (its conditional numerical reproducibility: on this Xeon the
    # rays update's digest changes with it) and ATen's AVX2 kernels (issue 25, README)
    for name, value in (("MKL_CBWR", "AVX2"), ("ATEN_CPU_CAPABILITY", "avx2")):
        if name not in environ:
            add[name] = value
    if add:
        add[PINNED_VAR] = ",".join(add)
    return add


def restart_pinned(argv: list[str] | None = None) -> dict[str, str]:
    """Run this command again in this process (``execve``: the same pid, so a parent waiting on
    it sees nothing change) with :func:`pin_kernels`' variables, so that this process too, not
    only its children, loads the pinned kernels; returns {} when there is nothing to pin (the
    environment sets both variables, or the CPU lacks AVX2), and then does not return at all
    otherwise. The second start finds the variables set and goes on."""
    add = {} if PINNED_VAR in os.environ else pin_kernels()
    if add:
        print("pinning kernels for this run: " + ", ".join(
            f"{k}={v}" for k, v in add.items() if k != PINNED_VAR), file=sys.stderr, flush=True)
        # orig_argv: the interpreter's own options and a -c program too, not only sys.argv
        argv = [sys.executable, *sys.orig_argv[1:]] if argv is None else argv
        os.execve(argv[0], argv, {**os.environ, **add})
    return add


# ------------------------------------------------------------------------------- the record
MACHINE_FILE = "machine.json"  # in the run directory (protocol.checkpoint.RUN_ENTRIES)


def record(run_dir: Path, resumed: bool = False) -> dict[str, Any]:
    """Append this process's :func:`describe` to ``run_dir``/MACHINE_FILE, whose ``learners``
    list holds one entry per learner process that trained the run: the first started it, each
    later one resumed it (a resume on another machine is visible). Returns the entry."""
    import json

    path = run_dir / MACHINE_FILE
    learners: list[Any] = []
    if resumed:
        try:
            earlier = json.loads(path.read_text())
            learners = list(earlier.get("learners") or []) if isinstance(earlier, dict) else []
        except (OSError, ValueError, RecursionError):  # none yet, or damaged: start again
            learners = []
    entry = {**describe(), "resumed": resumed}
    path.write_text(json.dumps({"learners": [*learners, entry]}, indent=1) + "\n")
    return entry
