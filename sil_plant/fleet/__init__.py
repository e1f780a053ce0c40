"""The fleet (issue 18): B vehicles in one batched computation, Monte Carlo campaigns, deployments.

`kernel` steps the plant (eq. 1, RK4, current, model error, thruster lag and faults), PPATC and the
allocator for B vehicles at once; `montecarlo` runs campaigns of it on Dask; `deploy` flies a survey
grid (`obfn-sil fleet`).
"""

from sil_plant.fleet.kernel import FleetConfig, FleetKernel, FleetResult, VehicleSpec, fly_fleet

__all__ = ["FleetConfig", "FleetKernel", "FleetResult", "VehicleSpec", "fly_fleet"]
