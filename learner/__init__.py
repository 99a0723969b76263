"""Learner process: stores streamed transitions (`learner.replay`) and trains (`learner.backends`).

Nothing here imports pygame; importing this package imports nothing heavy, so the numpy-only
replay can be used without torch.
"""
