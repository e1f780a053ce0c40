"""Test rigs shared by the tests (tests/) and the benchmarks (bench/); not shipped.

Outside setuptools' `packages.find`, so no wheel carries it: it is imported from the repository's
root, where pytest (rootdir) and `python -m bench.run` run.

* `mavlink_harness`: a stand-in vehicle, pymavlink ground stations and a clocked `Bench` around a
  real `MavlinkServer`, all on loopback.
* `loopback`: the autopilot's app and the plant in one process, in lockstep over the real sensor
  link (`Loopback`).
* `lockstep_sil`: one lockstep flight of the plant and the autopilot as two processes (the
  end-to-end tests' `fly_lockstep`).
* `robustness`: the fuzz inputs, the targets that check invariants, the child processes and the
  measured kill and fault runs (tests/robustness and bench/bench_robustness.py).
"""
