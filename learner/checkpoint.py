"""Moved to :mod:`protocol.checkpoint` (the protocol owns the model format); kept as an alias."""

from protocol.checkpoint import *  # noqa: F401,F403
from protocol.checkpoint import CheckpointError, load_weights, save_weights  # noqa: F401
