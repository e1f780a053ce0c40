"""Robustness rigs (issue 9), used by tests/robustness and bench/bench_robustness.py.

The inputs (`inputs`) are drawn from a `random.Random`: the bounded CI tests run a few dozen
inputs per hypothesis example from a seed hypothesis draws (derandomized, fixed example counts;
a failing seed is reported and replays), and `bench/bench_robustness.py` draws the same kinds from
seeded RNGs in the long run (10⁶ MAVLink and 10⁵ CAN inputs). Byte-level inputs (`st.binary`,
`st.text`) come from hypothesis directly. The targets (`targets`) feed them to the real components
and check every invariant after each input; a broken invariant raises `targets.Violation`.
`procs` holds the child processes of the kill tests and `runs` the measured kill and fault runs
that both the tests and the benchmark use.
"""
