"""Test set-up shared by every test: headless pygame, one torch thread, the repository on sys.path."""

import os
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # as launch.py: one BLAS thread per process

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

# A shell starts background jobs with SIGINT ignored, and an ignored signal stays ignored across
# exec: a suite started that way (`cmd &`, nohup, some CI runners) would hand its processes a
# Ctrl-C that does nothing, and the tests that press Ctrl-C would fail for that reason alone
# (a `train` whose SIGINT is ignored sees only its learner stop). The tests act as a terminal.
import signal  # noqa: E402

if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.fixture
def one_torch_thread() -> Iterator[object]:
    """Torch on one thread for the test, the caller's setting restored after; the torch module,
    or None where torch is not installed. Tiny nets gain nothing from threads, and on a busy
    2-core runner torch's spinning worker threads made a 200-update test 10x slower. A module
    whose every test wants it says ``pytestmark = pytest.mark.usefixtures("one_torch_thread")``."""
    try:
        import torch
    except ImportError:
        yield None
        return
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield torch
    torch.set_num_threads(before)
