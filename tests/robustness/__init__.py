"""Robustness and security (issue 9): bad input, faults, load; nothing crashes, nothing is lost,
no one gets in.

The rigs (inputs, targets, child processes, measured runs) are in `testkit.robustness`, shared
with `bench/bench_robustness.py`.
"""
