"""Flush-to-zero arithmetic for one learner update: subnormal floats become 0.

Adam keeps a moment per parameter and multiplies it by beta (0.9, 0.999) every update. The
parameters of a dead ReLU unit get no gradient, so their moments decay into float32's
subnormal range (below 1.18e-38) and stay there for good: with round-to-nearest,
0.9 x 1.4e-45 rounds back to 1.4e-45. On x86 every vector instruction that meets a subnormal
takes a microcode assist (about a hundred cycles), so a quick-profile run's Adam step, over
75,016 parameters of which a third were subnormal moments by 30,000 frames, cost 0.69 ms
instead of 0.17 ms (``launch.py bench learner`` names the figures): more than the update's
matrix products.

Inside :func:`flush_denormals` the calling thread runs with the SSE control register's FTZ
(results that would be subnormal are 0) and DAZ (subnormal inputs read as 0) bits set, as
``torch.set_flush_denormal(True)`` would set them, and the register is restored on the way
out, so nothing outside the update (the caller's own numpy) sees the change. What it changes in
the numbers: a moment below 1.18e-38 is 0 instead of a subnormal. A parameter's Adam step
from such a moment is below 1e-30, far under half an ulp of any weight the network has, so the
weights come out the same (measured: a quick-profile run's evaluation digests, issue 25); the
moments in a saved state differ in those entries only.

x86-64 with glibc only (``fegetenv``/``fesetenv`` from libm, MXCSR at byte 28 of fenv_t);
anywhere else it is a no-op and `ACTIVE` is False, so runs there keep IEEE subnormals.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import platform
from collections.abc import Iterator
from contextlib import contextmanager

_FTZ_DAZ = 0x8040  # MXCSR bit 15: flush to zero; bit 6: denormals are zero


class _Fenv(ctypes.Structure):
    """glibc's x86-64 fenv_t: the x87 environment (28 bytes), then MXCSR."""

    _fields_ = [("x87", ctypes.c_uint16 * 14), ("mxcsr", ctypes.c_uint32)]


def _libm() -> ctypes.CDLL | None:
    if platform.machine().lower() not in ("x86_64", "amd64") or platform.system() != "Linux":
        return None
    name = ctypes.util.find_library("m")
    try:
        lib = ctypes.CDLL(name or "libm.so.6")
        lib.fegetenv.argtypes = lib.fesetenv.argtypes = [ctypes.POINTER(_Fenv)]
        return lib
    except (OSError, AttributeError):
        return None


_LIBM = _libm()
ACTIVE = _LIBM is not None
"""Whether :func:`flush_denormals` changes anything on this machine."""


def mxcsr() -> int | None:
    """The calling thread's MXCSR (None where `ACTIVE` is False)."""
    if _LIBM is None:
        return None
    env = _Fenv()
    _LIBM.fegetenv(ctypes.byref(env))
    return int(env.mxcsr)


@contextmanager
def flush_denormals() -> Iterator[None]:
    """Run the block with FTZ and DAZ set on this thread; restore the caller's register."""
    if _LIBM is None:
        yield
        return
    saved = _Fenv()
    _LIBM.fegetenv(ctypes.byref(saved))
    if saved.mxcsr & _FTZ_DAZ == _FTZ_DAZ:  # already on (the caller's choice): leave it
        yield
        return
    flushing = _Fenv.from_buffer_copy(saved)
    flushing.mxcsr |= _FTZ_DAZ
    _LIBM.fesetenv(ctypes.byref(flushing))
    try:
        yield
    finally:
        _LIBM.fesetenv(ctypes.byref(saved))
