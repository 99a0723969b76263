"""The machine record (``protocol/provenance.py``) and the numbers that travel with a kernel set.

What can be held across machines is held here: :data:`KNOWN` lists the weights digest of a short
deterministic NumpyDQN update sequence (``benchmarks/kernels.py``: 50 updates of the quick
profile's rays network on fixed random batches) under each kernel set it was measured on, with
the numpy and OpenBLAS versions it ran (other versions may order their sums otherwise) and
its BLAS thread count (one, as launch.py and tests/conftest.py set; Haswell's kernels give
other bits with two). A process whose kernel set is listed must give that digest to the bit;
one whose is not skips, naming its own, so that the next machine of a new family can add its
row. The pinned check runs
the sequence in a child with ``--portable-kernels``' variables: on any AVX2 CPU whose
environment leaves them free, that child runs the Haswell row, whichever family it is.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from benchmarks.kernels import DIGEST_UPDATES, sequence_digest, update_sequence
from protocol.checkpoint import RUN_ENTRIES
from protocol.provenance import (
    ENV_VARS, MACHINE_FILE, PINNED_VAR, PORTABLE_CORE, blas, blas_call, cpu, describe,
    kernel_set, loaded_libraries, pin_kernels, record, summary_line,
)

ROOT = Path(__file__).resolve().parents[1]
KNOWN = [
    # Intel Xeon (Sapphire Rapids family: AVX-512, AMX), KVM, 2 cores; the machine's own kernels.
    {"blas_corename": "SkylakeX", "blas_threads": 1, "numpy_simd": ["X86_V3", "X86_V4", "AVX512_ICL", "AVX512_SPR"],
     "numpy": "2.4.6", "openblas": "0.3.31.188.0",
     "digest": "847170eedf83226fef8e4e3bee2858f6388beeb86c14d4eb39bc2e70f2c7937d"},
    # The same Xeon with --portable-kernels' variables: what any AVX2 CPU should give pinned.
    {"blas_corename": "Haswell", "blas_threads": 1, "numpy_simd": ["X86_V3"], "numpy": "2.4.6",
     "openblas": "0.3.31.188.0",
     "digest": "8efdecfa1c92c2f17dfd3ce4a840eecc2b8d86ac718174702b4811b94cac151e"},
]
"""Kernel set and versions -> the digest of DIGEST_UPDATES updates; add a row from a new CPU."""


def key_of(description: dict) -> dict:  # type: ignore[type-arg]
    """What a KNOWN row is matched on: the kernel set and the versions that order the sums."""
    return {**kernel_set(description), "numpy": (description.get("numpy") or {}).get("version"),
            "openblas": ((description.get("blas") or {}).get("build") or {}).get("version")}


def check_known(key: dict, digest: str) -> None:  # type: ignore[type-arg]
    """The KNOWN row of ``key`` holds ``digest``; a skip naming ``key`` where none is listed."""
    row = next((r for r in KNOWN if {k: r[k] for k in key} == key), None)
    if row is None:
        pytest.skip(f"no committed digest for this kernel set {key} (digest here {digest}); "
                    "add a KNOWN row from this machine")
    assert digest == row["digest"], (key, digest)


# ------------------------------------------------------------------------------- the digests
def test_this_process_gives_the_committed_digest_of_its_kernel_set():
    digest = sequence_digest(update_sequence(DIGEST_UPDATES))
    assert digest == sequence_digest(update_sequence(DIGEST_UPDATES))  # deterministic here
    check_known(key_of(describe()), digest)


def test_a_pinned_child_gives_the_portable_digest_on_any_avx2_cpu():
    pins = pin_kernels()
    program = ("import json; from benchmarks.kernels import *; from protocol.provenance import "
               "describe; from tests.test_provenance import key_of; print(json.dumps({'key': "
               "key_of(describe()), 'digest': sequence_digest(update_sequence(DIGEST_UPDATES))}))")
    out = subprocess.run([sys.executable, "-c", program], cwd=ROOT, capture_output=True,
                         text=True, env={**os.environ, **pins, "PYTHONPATH": str(ROOT)},
                         timeout=120, check=True)
    result = json.loads(out.stdout.splitlines()[-1])
    if "OPENBLAS_CORETYPE" in pins:  # the environment left it free: the child ran Haswell
        assert result["key"]["blas_corename"] == PORTABLE_CORE
        assert not any("AVX512" in t for t in result["key"]["numpy_simd"] or [])
    check_known(result["key"], result["digest"])


# ------------------------------------------------------------------------------- the record
def test_the_description_has_every_part_and_is_json():
    d = describe()
    assert set(d) == {"cpu", "blas", "numpy", "torch", "env", "pinned", "python"}
    assert set(d["env"]) == set(ENV_VARS)
    assert json.loads(json.dumps(d)) == d
    assert d["numpy"]["version"] and isinstance(d["numpy"]["simd"], list)
    if loaded_libraries("openblas"):  # numpy's BLAS here is OpenBLAS: its kernel set is named
        assert d["blas"]["corename"] and d["blas"]["library"]
        assert d["blas"]["corename"] in d["blas"]["config"]


def test_what_cannot_be_read_is_null_never_an_error(tmp_path):
    missing = tmp_path / "nothing"
    assert loaded_libraries("openblas", maps=missing) == []
    none = blas(libraries=[])
    assert none["library"] is None and none["corename"] is None and none["num_threads"] is None
    assert blas(libraries=[str(missing / "libopenblas.so")])["corename"] is None
    no_proc = cpu(missing)
    assert no_proc["vendor"] is None and no_proc["simd_flags"] is None
    assert no_proc["flags_sha256"] is None
    assert "torch" not in sys.modules or describe()["torch"]["loaded"]


def test_a_scipy_openblas_symbol_is_found_under_its_prefix_and_suffix():
    class Symbol:
        restype = None

        def __init__(self, value: object) -> None:
            self.value = value

        def __call__(self) -> object:
            return self.value

    class Library:
        scipy_openblas_get_corename64_ = Symbol(b"Zen\n")
        openblas_get_num_threads = Symbol(16)

    assert blas_call(Library(), "get_corename") == "Zen"
    assert blas_call(Library(), "get_num_threads") == 16
    assert blas_call(Library(), "get_config") is None


def test_cpuinfo_is_read_from_the_first_processor(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nvendor_id\t: AuthenticAMD\nmodel name\t: AMD EPYC 7B13\n"
                    "cpu family\t: 25\nflags\t\t: fpu sse4_2 avx avx2 fma\n\n"
                    "processor\t: 1\nvendor_id\t: Other\n")
    got = cpu(info)
    assert (got["vendor"], got["model_name"], got["family"]) == ("AuthenticAMD", "AMD EPYC 7B13",
                                                                 "25")
    assert got["simd_flags"] == ["sse4_2", "avx", "avx2", "fma"]


AVX512_HOST = {"cpu": {"simd_flags": ["avx", "avx2", "fma", "avx512f"]},
               "numpy": {"simd": ["X86_V3", "X86_V4", "AVX512_ICL", "AVX512_SPR"]}}
AVX2_HOST = {"cpu": {"simd_flags": ["avx", "avx2", "fma"]}, "numpy": {"simd": ["X86_V3"]}}


TORCH_PIN = {"MKL_CBWR": "AVX2", "ATEN_CPU_CAPABILITY": "avx2"}


@pytest.mark.parametrize("environ, host, want", [
    ({}, AVX512_HOST, {"OPENBLAS_CORETYPE": "Haswell",
                       "NPY_DISABLE_CPU_FEATURES": "X86_V4 AVX512_ICL AVX512_SPR", **TORCH_PIN,
                       PINNED_VAR: "OPENBLAS_CORETYPE,NPY_DISABLE_CPU_FEATURES,MKL_CBWR,"
                                   "ATEN_CPU_CAPABILITY"}),
    # The machine's own setting stands; only what it leaves free is set.
    ({"OPENBLAS_CORETYPE": "Zen", "MKL_CBWR": "COMPATIBLE"}, AVX512_HOST,
     {"NPY_DISABLE_CPU_FEATURES": "X86_V4 AVX512_ICL AVX512_SPR", "ATEN_CPU_CAPABILITY": "avx2",
      PINNED_VAR: "NPY_DISABLE_CPU_FEATURES,ATEN_CPU_CAPABILITY"}),
    ({"OPENBLAS_CORETYPE": "", "NPY_DISABLE_CPU_FEATURES": "AVX512_SPR", "MKL_CBWR": "AUTO",
      "ATEN_CPU_CAPABILITY": "default"}, AVX512_HOST, {}),
    ({}, AVX2_HOST, {"OPENBLAS_CORETYPE": "Haswell", **TORCH_PIN,
                     PINNED_VAR: "OPENBLAS_CORETYPE,MKL_CBWR,ATEN_CPU_CAPABILITY"}),
    # No AVX2: Haswell kernels would not run, so nothing is pinned.
    ({}, {"cpu": {"simd_flags": ["sse4_2", "avx"]}, "numpy": {"simd": []}}, {}),
    ({}, {"cpu": None, "numpy": None}, {}),
])
def test_pinning_sets_only_what_the_environment_leaves_free(environ, host, want):
    assert pin_kernels(environ, host) == want


def test_a_run_directory_gets_one_record_per_learner_process(tmp_path):
    assert MACHINE_FILE in RUN_ENTRIES  # a run's own file, not a foreign one
    first = record(tmp_path)
    record(tmp_path, resumed=True)
    learners = json.loads((tmp_path / MACHINE_FILE).read_text())["learners"]
    assert [e["resumed"] for e in learners] == [False, True]
    assert kernel_set(learners[0]) == kernel_set(first) == kernel_set(describe())
    (tmp_path / MACHINE_FILE).write_text("[not json")  # damaged: a resume starts the list again
    record(tmp_path, resumed=True)
    assert len(json.loads((tmp_path / MACHINE_FILE).read_text())["learners"]) == 1
    record(tmp_path)  # a new run starts its own list
    assert len(json.loads((tmp_path / MACHINE_FILE).read_text())["learners"]) == 1
    # A real learner's record (and its resumed one's) is held by tests/test_resume.py.


def test_the_summary_line_names_the_kernels_and_survives_a_damaged_record():
    line = summary_line({**AVX2_HOST, "cpu": {"model_name": "AMD EPYC", "vendor": "AMD"},
                         "blas": {"corename": "Zen"}, "pinned": ["OPENBLAS_CORETYPE"]})
    assert line == ("AMD EPYC (AMD), OpenBLAS kernels Zen, numpy SIMD X86_V3, pinned by the "
                    "run: OPENBLAS_CORETYPE")
    assert "unknown" in summary_line({"cpu": "x", "blas": 3, "numpy": {"simd": "bad"}})
