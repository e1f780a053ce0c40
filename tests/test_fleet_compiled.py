"""The fleet's compiled per-vehicle loops (sil_plant/fleet/compiled.py) against the single vehicle's
own code: the helix reference, η̇ = J(η)ν, the fixed products and the RBF network's output and
update, each for several vehicles at once and each vehicle on its own."""

from __future__ import annotations

import math

import numpy as np
import pytest

from autopilot.control.funnel import Funnel
from autopilot.control.rbf import RbfNetwork, RbfSpec
from autopilot.guidance.helix import Helix
from autopilot.vehicle.model import VehicleModel, kinematics
from autopilot.vehicle.params import DEFAULT_VEHICLE
from sil_plant.fleet import compiled
from sil_plant.fleet.kernel import FleetConfig, FleetKernel, VehicleSpec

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


def test_the_rbf_exponent_is_the_networks_basis_and_keeps_a_nan() -> None:
    """compiled.rbf_exponent, then exp: each vehicle's h(x) of `RbfNetwork.basis` for x = [e; ė]
    (eq. 18; the network forms c·x with BLAS, so to 1e-13), and bit for bit the ordered sums
    c_j Σx − (c_sq_j + Σx²/(2b²)); a NaN in x gives NaN, never a node at its peak."""
    B = 9
    net = RbfNetwork(RbfSpec(), (2.0,) * 6, 0.01)
    c = net._c_scaled
    assert np.all(c == c[:, :1])  # the paper's centres: one value per node
    e = np.ascontiguousarray(RNG.normal(0, 0.3, (6, B)))
    e_dot = np.ascontiguousarray(RNG.normal(0, 0.1, (6, B)))
    e[2, 7] = math.nan
    arg = np.empty((c.shape[0], B))
    compiled.rbf_exponent(
        np.ascontiguousarray(c[:, 0]), net._c_sq_scaled, net._inv_two_b2, e, e_dot, np.empty((2, B)), arg
    )
    h = np.exp(arg)
    x = np.vstack([e, e_dot])
    sx, sxx = x[0].copy(), x[0] * x[0]
    for i in range(1, 12):
        sx += x[i]
        sxx += x[i] * x[i]
    ordered = np.minimum(c[:, :1] * sx - (net._c_sq_scaled[:, None] + net._inv_two_b2 * sxx), 0.0)
    assert np.array_equal(arg, ordered, equal_nan=True)
    for b in range(B):
        if b == 7:
            assert np.isnan(h[:, b]).all()
        else:
            np.testing.assert_allclose(h[:, b], net.basis(x[:, b]), rtol=1e-13, atol=0.0)


def test_the_fleets_funnel_is_each_vehicles_own_and_re_arms_only_the_entry_at_its_edge() -> None:
    """FleetKernel._funnel (the vehicle's compiled funnel_terms over all 6·B entries laid flat)
    against each vehicle's own `Funnel.evaluate` from the same engagement: r, s and R⁻¹L bit for
    bit; one entry driven to its edge is re-armed there and counted, in that vehicle only."""
    B = 4
    rho_inf = (0.003, 0.004, 0.005, 0.006, 0.007, 0.008)  # one per DOF: the flat layout shows
    k = FleetKernel(
        [VehicleSpec(seed=20 + b) for b in range(B)], FleetConfig(duration_s=1.0, rho_inf=rho_inf)
    )
    spec = k.gains.funnel
    assert spec.rho_inf == rho_inf
    e0 = np.ascontiguousarray(RNG.normal(0, 0.05, (6, B)))
    k._engage(0.0, e0, np.ones((6, B), dtype=bool))
    funnels = [Funnel(spec) for _ in range(B)]
    for b, f in enumerate(funnels):
        f.reset(0.0, e0[:, b])
    t = 0.4
    e = np.ascontiguousarray(0.3 * e0)
    e[2, 1] = 50.0 * abs(e0[2, 1]) + 1.0  # far outside vehicle 1's heave funnel
    e_dot = np.ascontiguousarray(RNG.normal(0, 0.01, (6, B)))
    eta_d_ddot = np.ascontiguousarray(RNG.normal(0, 0.001, (6, B)))
    r, s, r_inv_L = k._funnel(t, e, e_dot, eta_d_ddot)
    lam = np.ascontiguousarray(k.lam[:, 0])
    for b, f in enumerate(funnels):
        terms = f.evaluate(t, e[:, b], e_dot[:, b], eta_d_ddot[:, b], lam)
        assert np.array_equal(r[:, b], terms.r), b
        assert np.array_equal(s[:, b], terms.s), b
        assert np.array_equal(r_inv_L[:, b], terms.r_inv_L), b
        assert np.array_equal(k.events[:, b], f.events), b
    assert k.events.sum() == 1 and k.events[2, 1] == 1
    assert k.t0[2, 1] == t and np.count_nonzero(k.t0) == 1
    assert k.first_rearm[1] == t and np.isnan(k.first_rearm[[0, 2, 3]]).all()
