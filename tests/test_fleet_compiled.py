"""The fleet's compiled per-vehicle loops (sil_plant/fleet/compiled.py) against the single vehicle's
own code: the helix reference, η̇ = J(η)ν, the fixed products and the RBF network's output and
update, each for several vehicles at once and each vehicle on its own."""

from __future__ import annotations

import math

import numpy as np
import pytest

from autopilot.control.rbf import RbfNetwork, RbfSpec
from autopilot.guidance.helix import Helix
from autopilot.vehicle.model import VehicleModel, kinematics
from autopilot.vehicle.params import DEFAULT_VEHICLE
from sil_plant.fleet import compiled

RNG = np.random.default_rng(11)
HELICES = [
    Helix(0.0, 2.0, 2.0, 0.1, math.pi / 2, 0.0, 0.5144),  # the paper's spiral
    Helix(-3.0, 5.0, 1.5, -0.2, 0.3, 1.0, 0.4, start_time_s=2.0, duration_s=30.0, heading_rad=0.7),
    Helix(10.0, -4.0, 0.0, 0.05, 0.0, 2.5, 0.0, start_time_s=0.0, duration_s=5.0, heading_rad=-1.2),
]


def _references(t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    def col(name: str) -> np.ndarray:
        return np.array([float(getattr(h, name)) for h in HELICES])

    dur = np.array([math.inf if h.duration_s is None else h.duration_s for h in HELICES])
    out = tuple(np.empty((6, len(HELICES))) for _ in range(3))
    compiled.helix_references(
        t,
        col("centre_north_m"),
        col("centre_east_m"),
        col("radius_m"),
        col("rate_rad_s"),
        col("phase_rad"),
        col("start_depth_m"),
        col("descent_rate_m_s"),
        col("start_time_s"),
        dur,
        col("heading_rad"),
        *out,
    )
    return out


@pytest.mark.parametrize("t", [0.0, 1.0, 2.0, 4.9, 5.0, 17.3, 32.0, 60.0])
def test_helix_references_are_each_helix_reference_bit_for_bit(t: float) -> None:
    eta_d, dot, ddot = _references(t)
    for b, h in enumerate(HELICES):  # before its start, moving, at and after its end: held at rest
        ref = h.reference(t)
        assert np.array_equal(eta_d[:, b], ref.eta_d), (t, b)
        assert np.array_equal(dot[:, b], ref.eta_d_dot), (t, b)
        assert np.array_equal(ddot[:, b], ref.eta_d_ddot), (t, b)


def test_earth_rates_are_the_models_kinematics_for_each_vehicle() -> None:
    model = VehicleModel(DEFAULT_VEHICLE)
    x = np.concatenate(
        [RNG.normal(0, 3, (40, 3)), RNG.normal(0, 0.4, (40, 3)), RNG.normal(0, 0.5, (40, 6))], axis=1
    )
    out = np.empty((6, 40))
    compiled.earth_rates(x, out)
    for b in range(40):
        xdot = model.state_derivative(x[b], np.zeros(6))  # its η̇ part: the same J(η)ν (eq. 2.40)
        assert np.array_equal(out[:, b], xdot[:6])
        assert np.allclose(out[:, b], kinematics(x[b, :6]) @ x[b, 6:], rtol=0, atol=1e-13)


def test_the_csr_product_is_the_dense_ordered_sum_and_the_matrix_product() -> None:
    M = RNG.normal(size=(8, 6))
    M[M < -0.5] = 0.0  # zeros in every pattern, a whole row of them too
    M[3] = 0.0
    v = RNG.normal(size=(6, 25))
    dense, sparse = np.empty((8, 25)), np.empty((8, 25))
    compiled.dense_matvec(M, v, dense)
    compiled.csr_matvec(*compiled.csr(M), v, sparse)
    assert np.array_equal(sparse, dense)  # a zero term adds nothing to the sum in order
    assert np.array_equal(sparse[3], np.zeros(25))
    assert np.allclose(dense, M @ v, rtol=0, atol=1e-12)
    one = np.empty((8, 1))
    compiled.csr_matvec(*compiled.csr(M), np.ascontiguousarray(v[:, 7:8]), one)
    assert np.array_equal(one[:, 0], sparse[:, 7])  # a vehicle's product does not depend on its batch


def test_the_rbf_output_and_update_are_the_networks_own() -> None:
    dt, B = 0.0025, 5
    nets = [RbfNetwork(RbfSpec(), (2.0,) * 6, 0.01) for _ in range(B)]
    J = nets[0].weights.shape[0]
    W = np.zeros((J, 6, B))
    h = np.ascontiguousarray(RNG.uniform(0, 1, (J, B)))
    for _ in range(20):
        s = np.ascontiguousarray(RNG.normal(size=(6, B)))
        for b, net in enumerate(nets):
            net.adapt(h[:, b], s[:, b], dt)
        compiled.rbf_adapt(W, h, nets[0]._gain, nets[0]._decay, s)
    for b, net in enumerate(nets):
        assert np.array_equal(W[:, :, b], net.weights)  # eq. (21) exact over dt, elementwise
    d_hat = np.empty((6, B))
    compiled.rbf_output(W, h, d_hat)
    for b, net in enumerate(nets):
        assert np.allclose(d_hat[:, b], net.estimate(h[:, b]), rtol=1e-13, atol=1e-15)  # eq. (19)
