"""Benchmarks: figures, not pass/fail tests. Each prints medians; run them via ``launch.py bench``."""
