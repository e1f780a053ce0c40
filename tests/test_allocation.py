"""Thrust allocation (issue 3, "Allocation"; issue 2, per-DOF maximum force and B0's rank).

Independent references: scipy's linprog (attainable scale, per-DOF limits), the closed-form
weighted generalised inverse, scipy's SLSQP (least-norm feasible thrusts), and demands built as
B0 f from thrusts f inside the limits (so known to be attainable). Health is each thruster's
effectiveness: the thrusters deliver B0 (health · f), the paper's B0 (I − K) of eq. (2).
"""

from __future__ import annotations

import re
from dataclasses import FrozenInstanceError

import numpy as np
import pytest
from scipy.linalg import null_space
from scipy.optimize import linprog, minimize

from autopilot import allocation
from autopilot.allocation import AllocationStage, ThrustAllocator
from autopilot.vehicle import DEFAULT_VEHICLE, ThrusterMount, allocation_matrix

SPEC = DEFAULT_VEHICLE.thruster
B0 = allocation_matrix(DEFAULT_VEHICLE.frame)
LO = np.full(8, -SPEC.max_reverse_N)
HI = np.full(8, SPEC.max_forward_N)
ALL_ONE_GROUP = ((0, 1, 2, 3, 4, 5),)


@pytest.fixture(scope="module")
def allocator() -> ThrustAllocator:
    return ThrustAllocator.for_vehicle(DEFAULT_VEHICLE)


def lp_max_scale(
    direction: np.ndarray,
    base: np.ndarray | None = None,
    health: np.ndarray | None = None,
    B: np.ndarray = B0,
) -> float:
    """max s with base + s·direction = B diag(health) f for some f inside the limits."""
    h = np.ones(8) if health is None else health
    base = np.zeros(6) if base is None else base
    bounds = [(lo, hi) if hk > 0 else (0.0, 0.0) for lo, hi, hk in zip(LO, HI, h)] + [(0.0, None)]
    res = linprog(
        np.r_[np.zeros(8), -1.0],
        A_eq=np.hstack([B * h, -direction[:, None]]),
        b_eq=base,
        bounds=bounds,
        method="highs",
    )
    assert res.status == 0, res.message
    return float(res.x[-1])


def inside_demands(rng: np.random.Generator, count: int, removed: int | None = None) -> np.ndarray:
    """Demands B0 f from thrusts inside the limits: half uniform, half at box vertices (the
    envelope's boundary and corners), with thruster `removed` held at zero."""
    f = rng.uniform(LO, HI, size=(count, 8))
    f[::2] = np.where(rng.random((len(f[::2]), 8)) < 0.5, LO, HI)
    if removed is not None:
        f[:, removed] = 0.0
    return f @ B0.T


def assert_valid(result: allocation.AllocationResult, health: np.ndarray | None = None) -> None:
    h = np.ones(8) if health is None else health
    assert np.all(np.isfinite(result.commands)) and np.all(np.isfinite(result.achieved_tau))
    assert np.abs(result.commands).max() <= 1.0
    np.testing.assert_allclose(SPEC.thrust_N(result.commands), result.thrust_N, atol=1e-9)
    np.testing.assert_allclose(B0 @ (h * result.thrust_N), result.achieved_tau, atol=1e-9)  # eq. (2)


def test_b0_rank_six_with_two_dimensional_null_space(allocator: ThrustAllocator) -> None:
    assert np.linalg.matrix_rank(B0) == 6
    _u, _sv, vt = np.linalg.svd(B0)
    null = vt[6:].T
    assert null.shape == (8, 2) and np.abs(B0 @ null).max() < 1e-12
    assert allocator.allocate(np.zeros(6)).full_rank


def test_unsaturated_demand_met_exactly(allocator: ThrustAllocator) -> None:
    rng = np.random.default_rng(1)
    met = 0
    for tau in rng.normal(0.0, 20.0, size=(200, 6)):
        r = allocator.allocate(tau)
        assert_valid(r)
        if r.stage is AllocationStage.PSEUDO_INVERSE:
            met += 1
            np.testing.assert_allclose(r.achieved_tau, tau, rtol=0, atol=1e-9)
            assert not r.saturated and r.scale == 1.0
    assert met > 150  # 20 N / N·m demands are well inside the envelope


def test_pseudo_inverse_is_the_minimum_weighted_norm_solution() -> None:
    weights = np.array([1.0, 2.0, 0.5, 1.0, 1.5, 1.0, 0.8, 1.2])
    health = np.array([1.0, 0.6, 1.0, 0.3, 1.0, 1.0, 0.9, 1.0])
    a = ThrustAllocator(B0, SPEC, weights=weights)
    tau = np.array([10.0, -8.0, 15.0, 2.0, -3.0, 4.0])
    w_inv = np.diag(weights)  # cost Σ f²/w on B = B0 diag(health): f = W⁻¹Bᵀ(B W⁻¹ Bᵀ)⁻¹ τ
    B = B0 * health
    expected = w_inv @ B.T @ np.linalg.solve(B @ w_inv @ B.T, tau)
    r = a.allocate(tau, health)
    assert r.stage is AllocationStage.PSEUDO_INVERSE
    np.testing.assert_allclose(r.thrust_N, expected, atol=1e-9)
    assert_valid(r, health)
    np.testing.assert_allclose(r.achieved_tau, tau, atol=1e-9)


def test_a_partly_failed_thruster_is_still_used_and_the_delivered_thrust_meets_the_demand(
    allocator: ThrustAllocator,
) -> None:
    """The paper's abrupt fault (eq. 32), a 50 % loss of T-1: delivered thrust B0 (I − K) f."""
    tau = np.array([60.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    healthy = allocator.allocate(tau)
    health = np.ones(8)
    health[0] = 0.5
    weak = allocator.allocate(tau, health)
    assert_valid(weak, health)
    np.testing.assert_allclose(B0 @ (health * weak.thrust_N), tau, atol=1e-9)  # what the plant gets
    # T-1 is still commanded, at no less than a healthy one's share (so the ESC detector keeps
    # judging it at the same command), delivers less than a healthy one would, and the other
    # horizontal thrusters make up the difference.
    assert abs(weak.thrust_N[0]) >= abs(healthy.thrust_N[0])
    assert abs(health[0] * weak.thrust_N[0]) < 0.6 * abs(healthy.thrust_N[0])
    assert np.abs(weak.thrust_N[1:4]).sum() > np.abs(healthy.thrust_N[1:4]).sum()
    # The same commands taken as a healthy thruster's (the old drop-or-keep view) would miss.
    assert np.abs(B0 @ (health * healthy.thrust_N) - tau).max() > 5.0


def test_fractional_health_envelope_lies_between_the_healthy_and_the_removed_one(
    allocator: ThrustAllocator,
) -> None:
    half, removed = np.ones(8), np.ones(8)
    half[0], removed[0] = 0.5, 0.0
    full, mid, out = (allocator.dof_limits(h) for h in (None, half, removed))
    assert np.all(out.upper <= mid.upper + 1e-9) and np.all(mid.upper <= full.upper + 1e-9)
    assert mid.upper[0] < full.upper[0] - 1.0 and mid.upper[0] > out.upper[0] + 1.0  # surge
    rng = np.random.default_rng(8)
    for tau in rng.normal(0.0, 150.0, size=(10, 6)):
        assert allocator.max_scale(tau, half) == pytest.approx(lp_max_scale(tau, health=half), rel=1e-9)
        r = allocator.allocate(tau, half)
        assert_valid(r, half)
        if not r.saturated:
            np.testing.assert_allclose(r.achieved_tau, tau, atol=1e-7)


@pytest.mark.parametrize("removed", range(8))
def test_seven_thrusters_meet_any_demand_inside_their_envelope(
    allocator: ThrustAllocator, removed: int
) -> None:
    rng = np.random.default_rng(10 + removed)
    health = np.ones(8)
    health[removed] = 0.0
    reduced = allocator.dof_limits(health)
    full = allocator.dof_limits()
    assert np.all(reduced.upper <= full.upper + 1e-9) and np.any(reduced.upper < full.upper - 1.0)
    for tau in inside_demands(rng, 60, removed):
        r = allocator.allocate(tau, health)
        assert_valid(r, health)
        assert r.commands[removed] == 0.0 and r.thrust_N[removed] == 0.0
        np.testing.assert_allclose(r.achieved_tau, tau, rtol=0, atol=1e-7)
        assert r.full_rank and not r.saturated


def test_saturated_demands_stay_in_range_and_keep_direction_per_group(allocator: ThrustAllocator) -> None:
    rng = np.random.default_rng(2)
    groups = allocator.priority
    scaled = 0
    for tau in rng.normal(0.0, 300.0, size=(100, 6)):
        r = allocator.allocate(tau)
        assert_valid(r)
        if r.stage is not AllocationStage.SCALED:
            continue
        scaled += 1
        assert r.saturated and r.scale < 1.0
        for group, s in zip(groups, r.group_scales):
            idx = list(group)
            want, got = tau[idx], r.achieved_tau[idx]
            cosine = want @ got / (np.linalg.norm(want) * np.linalg.norm(got))
            assert cosine > 1 - 1e-9
            np.testing.assert_allclose(got, s * want, atol=1e-7)
    assert scaled > 80


def test_priority_groups_take_the_largest_scale_in_order(allocator: ThrustAllocator) -> None:
    rng = np.random.default_rng(3)
    first, second = (np.isin(np.arange(6), g).astype(float) for g in allocator.priority)
    for tau in rng.normal(0.0, 250.0, size=(12, 6)):
        r = allocator.allocate(tau)
        s1, s2 = r.group_scales
        assert s1 == pytest.approx(min(1.0, lp_max_scale(tau * first)), abs=1e-6)
        assert s2 == pytest.approx(min(1.0, lp_max_scale(tau * second, base=s1 * tau * first)), abs=1e-6)


def test_priority_order_on_a_coupled_frame() -> None:
    # Horizontal thrusters 10 cm off the centre line in z and vertical ones tilted 20° outward:
    # every thruster now acts on both groups, so the order decides who gets the thrust.
    c, s = np.cos(np.radians(20)), np.sin(np.radians(20))
    frame = tuple(
        ThrusterMount(m.name, (m.position_m[0], m.position_m[1], 0.1), m.direction)
        if k < 4
        else ThrusterMount(m.name, m.position_m, (0.0, s * np.sign(m.position_m[1]), c))
        for k, m in enumerate(DEFAULT_VEHICLE.frame)
    )
    B = allocation_matrix(frame)
    a = ThrustAllocator(B, SPEC)
    first, second = (np.isin(np.arange(6), g).astype(float) for g in a.priority)
    rng = np.random.default_rng(6)
    for tau in rng.normal(0.0, 250.0, size=(12, 6)):
        r = a.allocate(tau)
        assert np.abs(r.commands).max() <= 1.0
        np.testing.assert_allclose(B @ r.thrust_N, r.achieved_tau, atol=1e-9)
        s1, s2 = r.group_scales
        assert s1 == pytest.approx(min(1.0, lp_max_scale(tau * first, B=B)), abs=1e-6)
        s2_lp = lp_max_scale(tau * second, base=s1 * tau * first, B=B)
        assert s2 == pytest.approx(min(1.0, s2_lp), abs=1e-6)
        np.testing.assert_allclose(r.achieved_tau, s1 * tau * first + s2 * tau * second, atol=1e-6)


def test_single_group_scaling_is_maximal_and_parallel() -> None:
    a = ThrustAllocator(B0, SPEC, priority=ALL_ONE_GROUP)
    rng = np.random.default_rng(4)
    health = np.ones(8)
    health[5] = 0.0
    for h in (None, health):
        for tau in rng.normal(0.0, 200.0, size=(15, 6)):
            r = a.allocate(tau, h)
            assert_valid(r, h)
            assert r.scale == pytest.approx(min(1.0, lp_max_scale(tau, health=h)), abs=1e-6)
            np.testing.assert_allclose(r.achieved_tau, r.scale * tau, atol=1e-7)
            assert a.max_scale(tau, h) == pytest.approx(lp_max_scale(tau, health=h), rel=1e-9)


def test_null_space_resolves_a_feasible_demand_the_pseudo_inverse_saturates(
    allocator: ThrustAllocator,
) -> None:
    # Vertical thrusters only: heave with some roll and pitch, scaled so that the pseudo-inverse
    # asks 8 % more than the forward limit of the most loaded thruster (T7). The null direction
    # (+1, -1, -1, +1) on T5..T8 moves T7 down and T5 up, and a shift of about 5-10 % of the limit
    # brings all four inside: feasible, but not for the plain pseudo-inverse.
    base = np.array([0.0, 0.0, 160.0, 12.8, 11.2, 0.0])
    tau = base * (1.08 * SPEC.max_forward_N / (np.linalg.pinv(B0) @ base).max())
    plain = np.linalg.pinv(B0) @ tau
    assert plain.max() > SPEC.max_forward_N
    r = allocator.allocate(tau)
    assert_valid(r)
    assert r.stage is AllocationStage.NULL_SPACE and not r.saturated
    np.testing.assert_allclose(r.achieved_tau, tau, rtol=0, atol=1e-9)
    # ... and it is the least-norm thrust inside the limits (SLSQP as the independent solver).
    ref = minimize(
        lambda f: f @ f,
        plain.clip(LO, HI),
        jac=lambda f: 2 * f,
        bounds=list(zip(LO, HI)),
        constraints=[{"type": "eq", "fun": lambda f: B0 @ f - tau, "jac": lambda f: B0}],
        method="SLSQP",
        options={"ftol": 1e-12, "maxiter": 200},
    )
    assert ref.success
    np.testing.assert_allclose(r.thrust_N, ref.x, atol=1e-4)


def least_norm_inside_limits(f0: np.ndarray, null: np.ndarray) -> np.ndarray:
    """f0 + N z of least norm inside [LO, HI], over the null coordinates z (SLSQP)."""
    ref = minimize(
        lambda z: (f0 + null @ z) @ (f0 + null @ z) / 1e3,
        np.zeros(null.shape[1]),
        jac=lambda z: 2 * null.T @ (f0 + null @ z) / 1e3,
        constraints=[
            {"type": "ineq", "fun": lambda z: HI - f0 - null @ z, "jac": lambda z: -null},
            {"type": "ineq", "fun": lambda z: f0 + null @ z - LO, "jac": lambda z: null},
        ],
        method="SLSQP",
        options={"ftol": 1e-14, "maxiter": 500},
    )
    assert ref.success, ref.message
    return f0 + null @ ref.x


def test_null_space_shift_is_least_norm_under_fractional_health(allocator: ThrustAllocator) -> None:
    rng = np.random.default_rng(5)
    checked = 0
    for tau in inside_demands(rng, 120)[1::2]:  # uniform thrusts: interior demands
        health = rng.uniform(0.5, 1.0, 8)
        r = allocator.allocate(tau, health)
        if r.stage is not AllocationStage.NULL_SPACE:
            continue
        assert_valid(r, health)
        np.testing.assert_allclose(r.achieved_tau, tau, rtol=0, atol=1e-7)
        # Reference: the same QP on B = B0 diag(health) over its two null coordinates,
        # f = f0 + N z, by SLSQP.
        B = B0 * health
        np.testing.assert_allclose(
            r.thrust_N, least_norm_inside_limits(np.linalg.pinv(B) @ tau, null_space(B)), atol=1e-4
        )
        checked += 1
        if checked == 10:
            break
    assert checked == 10


def _documented_limits() -> np.ndarray:
    row = r"\|\s*(surge|sway|heave|roll|pitch|yaw)\s*\|[^|]*\|\s*([-\d.]+)\s*\|\s*([-\d.]+)\s*\|"
    rows = re.findall(row, allocation.__doc__)
    assert [r[0] for r in rows] == ["surge", "sway", "heave", "roll", "pitch", "yaw"]
    return np.array([[float(r[1]) for r in rows], [float(r[2]) for r in rows]])


@pytest.mark.parametrize("health_case", ["healthy", "T1 removed"])
def test_dof_limits_match_documentation_and_allocation(allocator: ThrustAllocator, health_case: str) -> None:
    health = None
    if health_case == "T1 removed":
        health = np.ones(8)
        health[0] = 0.0
    limits = allocator.dof_limits(health)
    if health is None:
        doc = _documented_limits()
        np.testing.assert_allclose(limits.upper, doc[0], atol=0.051)
        np.testing.assert_allclose(limits.lower, doc[1], atol=0.051)
        assert np.all(limits.symmetric < 370.0)  # the paper's Remark 5 figure is not reached
    for j in range(6):
        for bound in (limits.upper[j], limits.lower[j]):
            axis = np.zeros(6)
            axis[j] = 1.0
            # Facets (the allocator's envelope) and the LP are independent computations.
            assert allocator.max_scale(np.sign(bound) * axis, health) == pytest.approx(abs(bound), rel=1e-9)
            inside = allocator.allocate(0.999 * bound * axis, health)
            assert_valid(inside)
            np.testing.assert_allclose(inside.achieved_tau, 0.999 * bound * axis, atol=1e-7)
            outside = allocator.allocate(1.01 * bound * axis, health)
            assert_valid(outside)
            assert outside.saturated
            assert outside.achieved_tau[j] == pytest.approx(bound, rel=1e-7)


def test_asymmetric_limits_reach_full_command_both_ways(allocator: ThrustAllocator) -> None:
    limits = allocator.dof_limits()
    forward = allocator.allocate(np.array([2 * limits.upper[0], 0, 0, 0, 0, 0]))
    reverse = allocator.allocate(np.array([2 * limits.lower[0], 0, 0, 0, 0, 0]))
    np.testing.assert_allclose(forward.commands[:4], 1.0, atol=1e-9)  # 51.5 N each
    np.testing.assert_allclose(reverse.commands[:4], -1.0, atol=1e-9)  # 40.2 N each
    np.testing.assert_allclose(reverse.thrust_N[:4], -SPEC.max_reverse_N, atol=1e-7)


def test_rank_loss_gives_the_least_squares_best(allocator: ThrustAllocator) -> None:
    health = np.array([0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0, 1.0])  # one horizontal thruster left
    tau = np.array([12.0, 5.0, 30.0, 4.0, -3.0, 6.0])
    r = allocator.allocate(tau, health)
    assert_valid(r, health)
    assert not r.full_rank and r.saturated
    assert np.all(r.commands[:3] == 0.0)
    active = B0[:, 3:]
    np.testing.assert_allclose(active.T @ (tau - r.achieved_tau), 0.0, atol=1e-9)  # residual ⟂ range
    np.testing.assert_allclose(r.achieved_tau[2:5], tau[2:5], atol=1e-9)  # vertical DOF untouched
    dead = allocator.allocate(tau, np.zeros(8))
    assert dead.saturated and dead.scale == 0.0 and np.all(dead.commands == 0.0)


def test_health_layout_is_built_once_per_health_vector(monkeypatch: pytest.MonkeyPatch) -> None:
    a = ThrustAllocator(B0, SPEC)
    calls = []
    original = a._build
    monkeypatch.setattr(a, "_build", lambda h: calls.append(h.copy()) or original(h))
    health = np.ones(8)
    health[2] = 0.5
    tau = np.array([30.0, 10.0, 20.0, 1.0, 2.0, 3.0])
    first = a.allocate(tau, health)
    for _ in range(5):
        again = a.allocate(tau, health.copy())
        a.allocate(tau)
    assert len(calls) == 1
    np.testing.assert_array_equal(first.commands, again.commands)
    health[2] = 0.25
    a.allocate(tau, health)
    assert len(calls) == 2


def test_bad_input_is_a_clear_error(allocator: ThrustAllocator) -> None:
    good = np.zeros(6)
    for tau, message in (
        (np.zeros(5), "tau"),
        (np.zeros((6, 1)), "tau"),
        (np.array([0, 0, np.nan, 0, 0, 0]), "finite"),
        (np.array([np.inf, 0, 0, 0, 0, 0]), "finite"),
    ):
        with pytest.raises(ValueError, match=message):
            allocator.allocate(tau)
    for health in (np.ones(7), np.full(8, 1.5), np.full(8, -0.1), np.r_[np.ones(7), np.nan]):
        with pytest.raises(ValueError, match="health"):
            allocator.allocate(good, health)
    with pytest.raises(ValueError, match="B0"):
        ThrustAllocator(B0[:5], SPEC)
    with pytest.raises(ValueError, match="weights"):
        ThrustAllocator(B0, SPEC, weights=np.r_[np.ones(7), 0.0])
    with pytest.raises(ValueError, match="priority"):
        ThrustAllocator(B0, SPEC, priority=((0, 1, 2), (2, 3, 4, 5)))
    with pytest.raises(FrozenInstanceError):
        allocator.allocate(good).scale = 2.0  # type: ignore[misc]
