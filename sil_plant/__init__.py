"""The simulator around the vehicle, in rooms that say what they hold:

- `world`: the simulated world: the plant (eq. 1 with RK4), the Gauss–Markov current, the model
  error, the thrusters with their lag and faults, the sensors and their records;
- `io`: the plant's I/O: the sensor link, the ESC nodes on the CAN bus, the lockstep clock gate
  and the emulated command timing;
- `scenarios`: world files and the suite's scenario files (one schema), the runner and its
  metric registry;
- `experiments`: the paper's campaign, the demo, `obfn-sil paper` and the feasibility sweep;
- `fleet`: the batched kernel, `obfn-sil fleet` and the Monte Carlo campaigns on Dask;
- the processes: `cli` (`obfn-plant`), `sil_launch` and `sil_up` (plant and autopilot started
  together), `sil_cli` (`obfn-sil`).
"""
