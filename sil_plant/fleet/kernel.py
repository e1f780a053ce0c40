"""The batched kernel (issue 18, item 1): B vehicles stepped at once, perfect sensors.

One tick for every vehicle b = 0..B−1, exactly what `sil_plant.experiments.campaign.fly` does for one:

  the truth of tick i (η, η̇ = J(η)ν) → the state ring of the loop's delay (the controller sees
  tick i − d, ticks before 0 extrapolated back along the glide) → PPATC (ZOH-safe form, rules
  (i)-(vii) of autopilot/control/ppatc.py: funnel eqs. 5-15 with edge re-arms, RBF eqs. 16-21,
  μ̂ of eq. 22 projected, the lag compensator (L1)-(L2), κ of (L3), the state's age predicted,
  conditional integration) → the allocator (autopilot/allocation.py: the healthy layout's weighted
  pseudo-inverse; where a thruster limit is hit, the priority-group scaling on the attainable
  set's facets and the least-norm null-space candidate, all vectorised over the saturated
  vehicles) → the plant over [t_i, t_i+1] (RK4 of eq. 1 at 1 kHz with the remainder step, the
  thrusters' exact first-order lag and step mean, faults eqs. 32/33, OFF, intermittent, the
  Gauss–Markov current of eq. 31 stepped exactly after each RK4 step).

Per vehicle: its own seed (SeedSequence(seed).spawn(3), as `Plant`: model error, current, sensors),
its own truth parameters, current realisation, fault and reference (a `Helix`). Nothing couples
vehicles: every operation is elementwise along the vehicle axis or a per-vehicle contraction, and
each current draws from that vehicle's own generator (tests/test_fleet_kernel.py perturbs one
vehicle and checks the others bit for bit).

Equations written once? The scalar code is the autopilot's (its `Pipeline`); this is a second,
batched path kept for speed, and tests/test_fleet_kernel.py holds B = 1 to `campaign.fly` within
1e-9 over a whole 60 s flight (η and thruster commands). Constants that do not depend on the
vehicle (κ, α and β of the compensator, the RBF's decay, the allocator's layout) are taken from
the scalar objects themselves, so they cannot drift.

Layout: arrays handed in and out have the vehicle axis first ((B, 6), (B, 8)); inside, states are
component-major ((12, B)), so that each component is one contiguous vector of B floats.

Controllers: PPATC (its ZOH-safe form, with the ablations and the low-gain case of
`campaign.gains_for`), ATC (eqs. 35-37) and the PID (autopilot/control/pid.py), each held to
`campaign.fly` at B = 1 (tests/test_fleet_kernel.py); not PPATC-paper. Perfect sensors only; the
noisy sensors and the navigation filter are not batched: `FleetConfig.batched` says whether a loop
is the kernel's, and sil_plant/fleet/scalar.py flies the others one vehicle at a time.

Compiled parts (sil_plant/fleet/compiled.py, numba, cached): the truth's η̇ (by
`autopilot.vehicle.kernels.earth_velocity`), the plant (eq. 1 by `kernels.rk4_step`), M_η(a − A)
with ν̇ from `kernels.state_derivative`, the helix references, the RBF network's output and update,
and the fixed products; each vehicle's arithmetic on its own. ESC fault detection, on request, is
the vehicle's own monitor (sil_plant/fleet/detect.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

import numpy as np

from autopilot.allocation import _ONE as ALLOC_ONE
from autopilot.allocation import ThrustAllocator
from autopilot.control import ControllerKind, PIDGains, PPATCGains
from autopilot.control.actuator import SATURATION_TOLERANCE, ControlLoop, loop_gain_limit
from autopilot.control.funnel import Engagement, branch_bounds, engaged_rho0, performance
from autopilot.control.kernels import N_TERMS, funnel_terms
from autopilot.control.rbf import RbfNetwork
from autopilot.control.types import per_dof
from autopilot.guidance.helix import HeadingPolicy, Helix, paper_spiral
from autopilot.vehicle.model import VehicleModel, kinematics
from autopilot.vehicle.params import ThrusterSpec, VehicleParams
from sil_plant.experiments.campaign import (
    INITIAL_OFFSET,
    NAV_RHO_INF,
    PaperCase,
    RunSpec,
    funnel_for,
    gains_for,
    loop_spec,
    vehicle_for,
)
from sil_plant.fleet import compiled
from sil_plant.fleet.detect import FaultWatch
from sil_plant.world.current import _BLOCK, CurrentConfig
from sil_plant.world.model_error import PAPER_MODEL_ERROR, perturbed_params
from sil_plant.world.plant import STEP_EPS, seed_streams
from sil_plant.world.thrusters import FaultKind, ThrusterFault

_PI = math.pi
# The controllers the kernel batches. Not PPATC-paper; not PID-matched either: its 310 s⁻¹ gain
# takes the batched path's 1e-12 rounding to 1.7e-6 in u, so it flies one vehicle at a time.
KERNEL_LABELS = ("PPATC", "PPATC-no-robust", "PPATC-no-rbf", "ATC", "PID")
_TWO_PI = 2.0 * math.pi
FAULT_KINDS = {
    "none": FaultKind.NONE,
    "abrupt": FaultKind.ABRUPT,
    "incipient": FaultKind.INCIPIENT,
    "off": FaultKind.OFF,
    "intermittent": FaultKind.INTERMITTENT,
}


@dataclass(frozen=True)
class VehicleSpec:
    """One vehicle of a batch. Seeds: `seed` seeds everything as `Plant` does (SeedSequence(seed)
    .spawn(3): model error, current, sensors); `model_seed` / `current_seed`, when given, replace
    the model-error or the current stream by SeedSequence(that seed).spawn(3)'s own (so a campaign
    can cross them). Fault: kind on thruster `fault_thruster` (0-based) from `fault_onset_s`
    (`FaultKind.STUCK` is not batched)."""

    seed: int = 1
    fault_kind: FaultKind = FaultKind.ABRUPT
    fault_thruster: int = 0
    fault_onset_s: float = 30.0
    fault_loss: float = 0.5
    fault_tau_s: float = 5.0
    fault_period_s: float = 2.0
    fault_duty: float = 0.5
    helix: Helix = field(default_factory=paper_spiral)
    model_error: float = PAPER_MODEL_ERROR
    model_seed: int | None = None
    current_seed: int | None = None

    def __post_init__(self) -> None:
        kind = FaultKind(self.fault_kind)
        object.__setattr__(self, "fault_kind", kind)
        if kind is FaultKind.STUCK:
            raise ValueError("a STUCK thruster is not batched (use campaign.fly)")
        if not 0 <= int(self.fault_thruster) < 8:
            raise ValueError(f"fault_thruster must be 0..7, got {self.fault_thruster!r}")
        if self.helix.heading is not HeadingPolicy.FIXED:
            raise ValueError("the batched reference is a helix with a fixed heading")
        if not 0.0 <= self.fault_loss <= 1.0:
            raise ValueError(f"fault_loss must lie in [0, 1], got {self.fault_loss!r}")

    @property
    def fault(self) -> ThrusterFault | None:
        """The vehicle's fault on `fault_thruster` (None: healthy)."""
        if self.fault_kind is FaultKind.NONE:
            return None
        return ThrusterFault(
            self.fault_kind,
            self.fault_onset_s,
            self.fault_loss,
            self.fault_tau_s,
            self.fault_period_s,
            self.fault_duty,
        )


@dataclass(frozen=True)
class FleetConfig:
    """The loop every vehicle of a batch flies (one `RunSpec`'s worth: case gains, label, loop)."""

    duration_s: float = 60.0
    loop_rate_hz: float = 400.0
    lag_s: float = 0.05
    delay_ticks: int = 1
    label: str = "PPATC"  # KERNEL_LABELS batched; any campaign label one vehicle at a time (scalar.py)
    case: PaperCase = PaperCase.ABRUPT  # LOW_GAIN halves λ and K2; the fault is each vehicle's
    rho_inf: float | tuple[float, ...] | None = None
    thrust_scale: float = 1.0
    sensors: str = "perfect"
    internal_rate_hz: float = 1000.0
    record: bool = False  # keep η, η_d, u per tick (small B only: (ticks, B, 6) floats)
    detect: bool = False  # run the vehicle's ESC health monitor over the batch (detect.FaultWatch)

    def run_spec(self) -> RunSpec:
        """The loop as one `RunSpec` (seed aside). Default sensors: the declared ρ∞ is
        `NAV_RHO_INF` (3σ of the navigation filter on the spiral) unless `rho_inf` says otherwise."""
        rho_inf = self.rho_inf
        if rho_inf is None and self.sensors == "default":
            rho_inf = NAV_RHO_INF
        return RunSpec.for_label(
            self.label,
            self.case,
            loop_rate_hz=self.loop_rate_hz,
            duration_s=self.duration_s,
            lag_s=float(self.lag_s),
            delay_ticks=int(self.delay_ticks),
            rho_inf=rho_inf,
            thrust_scale=self.thrust_scale,
            sensors=self.sensors,
        )

    @property
    def batched(self) -> bool:
        """Whether the kernel flies this loop: perfect sensors and a controller it batches (the
        others fly one vehicle at a time through `campaign.fly`, sil_plant/fleet/scalar.py)."""
        return self.sensors == "perfect" and self.label in KERNEL_LABELS


@dataclass
class FleetResult:
    """Streamed metrics per vehicle (arrays of B) and, with `record`, the histories."""

    t_end: float
    ticks: int
    outside: np.ndarray  # (B,) (sample, DOF) pairs outside the declared funnel
    rearms: np.ndarray  # (B,) funnel edge re-arms (each a violation)
    first_violation_s: np.ndarray  # (B,) NaN if none
    max_error_after_convergence: np.ndarray  # (B, 6) max |e_i| for t ≥ t_converged, m and rad
    final_error: np.ndarray  # (B, 6) true error at the last tick
    energy_J: np.ndarray  # (B,) electrical energy of the eight thrusters (ESC model, commanded thrust)
    saturated_ticks: np.ndarray  # (B,) ticks where the allocator could not meet the demand
    mu_hat: np.ndarray  # (B,) the μ̂ the last tick flew (the pipeline's TickResult.mu_hat; 0 for the PID)
    t_converged: np.ndarray  # (B,)
    fault_detected: np.ndarray | None = None  # (B,) bool: its faulted thruster flagged after onset
    detection_delay_s: np.ndarray | None = None  # (B,) onset to flag, NaN if not detected
    false_alarm: np.ndarray | None = None  # (B,) another thruster flagged (or before onset)
    nav_error_m: np.ndarray | None = None  # (B,) default sensors: |p̂ − p| at the last tick (scalar.py)
    eta: np.ndarray | None = None  # (ticks, B, 6)
    eta_d: np.ndarray | None = None
    u: np.ndarray | None = None  # (ticks, B, 8)

    @property
    def violations(self) -> np.ndarray:
        return self.outside + self.rearms

    @property
    def held(self) -> np.ndarray:
        return self.violations == 0

    @classmethod
    def concat(cls, parts: list[FleetResult]) -> FleetResult:
        """Batches' results as one, in order (every per-vehicle array joined on its vehicle axis;
        histories are not kept across batches)."""
        kw = {}
        for f in fields(cls):
            vals = [getattr(p, f.name) for p in parts]
            if f.name in ("t_end", "ticks"):
                kw[f.name] = vals[0]
            elif f.name in ("eta", "eta_d", "u") or vals[0] is None:
                kw[f.name] = None
            else:
                kw[f.name] = np.concatenate(vals, axis=0)
        return cls(**kw)


def _seeds(v: VehicleSpec) -> tuple[np.random.SeedSequence, np.random.SeedSequence]:
    ss_model, ss_current, _ = seed_streams(v.seed, v.model_seed, v.current_seed)
    return ss_model, ss_current


def _matvec(M: np.ndarray, v: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """M v per vehicle: M (n, m) shared or (n, m, B) per vehicle; v (m, B). Accumulated over j in
    order, elementwise along the vehicle axis (no BLAS: its blocking depends on B, and with it the
    rounding), so a vehicle's result does not depend on the batch it is in."""
    if M.ndim == 2:
        acc = np.empty((M.shape[0],) + v.shape[1:]) if out is None else out
        compiled.dense_matvec(np.ascontiguousarray(M, dtype=float), np.ascontiguousarray(v, dtype=float), acc)
    else:
        acc = np.multiply(M[:, 0], v[0], out=out)
        for j in range(1, M.shape[1]):
            acc += M[:, j] * v[j]
    return acc


class _Sparse:
    """y = M v for a fixed M (n, m) shared by the vehicles, v (m, B): `compiled.csr_matvec` on M's
    non-zero entries (each row over them in column order, vehicle by vehicle)."""

    def __init__(self, M: np.ndarray) -> None:
        self.n = M.shape[0]
        self._csr = compiled.csr(np.ascontiguousarray(M, dtype=float))

    def __call__(self, v: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        v = np.ascontiguousarray(v, dtype=float)
        y = np.empty((self.n,) + v.shape[1:]) if out is None or not out.flags.c_contiguous else out
        compiled.csr_matvec(*self._csr, v, y)
        if out is not None and y is not out:
            out[...] = y
        return y


def esc_power_W(f: np.ndarray, thr: ThrusterSpec) -> np.ndarray:
    """Electrical power of the eight thrusters of each vehicle (W, (B,)) at thrusts f (8, B), N:
    the ESC model's idle current and current ∝ (|T| / T_max)^{3/2} (`ThrusterBank.telemetry`)."""
    share = np.minimum(np.abs(f) / np.where(f >= 0.0, thr.max_forward_N, thr.max_reverse_N), 1.0)
    idle_W, full_W = thr.supply_voltage_V * thr.idle_current_A, thr.supply_voltage_V * thr.max_current_A
    return f.shape[0] * idle_W + full_W * _rowsum(share**1.5)


def _rowsum(a: np.ndarray) -> np.ndarray:
    """Σ over the first axis, row after row (numpy's own reduction sums a contiguous axis pairwise,
    so for B = 1 it would round differently from B > 1)."""
    acc = a[0].copy()
    for i in range(1, a.shape[0]):
        acc += a[i]
    return acc


def _wrap(e: np.ndarray) -> None:
    """Angle errors (rows 3..5) wrapped to [−π, π) in place, only where outside (types.tracking_error)."""
    v = e[3:6]
    bad = ~((v >= -_PI) & (v < _PI))
    if bad.any():
        v[bad] = (v[bad] + _PI) % _TWO_PI - _PI


class FleetKernel:
    """B vehicles, one tick at a time (`step`) or a whole flight (`run`)."""

    def __init__(self, vehicles: list[VehicleSpec], config: FleetConfig | None = None) -> None:
        if not vehicles:
            raise ValueError("a fleet needs at least one vehicle")
        self.config = cfg = config if config is not None else FleetConfig()
        if not cfg.batched:
            raise ValueError(
                f"the batched kernel flies PPATC (and ablations), ATC and PID with perfect sensors, not "
                f"{cfg.label} with sensors={cfg.sensors!r}: sil_plant.fleet.scalar flies those"
            )
        self.spec = spec = cfg.run_spec()
        self.vehicles = list(vehicles)
        B = self.B = len(vehicles)
        nominal: VehicleParams = vehicle_for(spec)
        self.kind = spec.controller
        self.gains: PPATCGains | PIDGains = gains_for(spec)
        self.dt = 1.0 / spec.loop_rate_hz
        self.n_ticks = round(spec.duration_s * spec.loop_rate_hz) + 1
        self.h = 1.0 / cfg.internal_rate_hz
        self.d = int(spec.delay_ticks)

        # ---- truth: per-vehicle parameters and currents
        truth_models = []
        self._rngs = []
        for v in vehicles:
            ss_model, ss_current = _seeds(v)
            params = perturbed_params(nominal, v.model_error, np.random.default_rng(ss_model))
            truth_models.append(VehicleModel(params))
            self._rngs.append(np.random.default_rng(ss_current))
        # what compiled.advance reads: each vehicle's own `VehicleModel._kernel_params`, stacked
        self.truth_params = tuple(
            np.ascontiguousarray(np.stack([m._kernel_params[j] for m in truth_models])) for j in range(5)
        )
        self.B0 = np.ascontiguousarray(truth_models[0].B0, dtype=float)  # geometry is not perturbed
        thr = nominal.thruster
        self.max_fwd, self.max_rev = float(thr.max_forward_N), float(thr.max_reverse_N)
        self.spec_thr = thr
        self.tc = float(spec.lag_s)
        cur = CurrentConfig()
        self.current_cfg = cur
        d = np.asarray(cur.direction_ned, dtype=float)
        cur_dir = d / np.linalg.norm(d)
        self._cur = np.array([*cur_dir, float(cur.enabled), cur.mu_per_s, cur.stationary_mean_m_s])
        self._cur2 = np.array([cur.noise_variance, cur.bound_m_s])
        self._normals = np.empty((B, 0))
        self._next = 0
        self._ensure_normals(1)
        sd = math.sqrt(cur.stationary_variance)
        z0 = self._normals[:, self._next]
        self._next += 1
        self.speed = np.array([self._clamp_scalar(cur.stationary_mean_m_s + sd * z) for z in z0])

        # ---- faults: one per vehicle
        self.f_idx = np.array([int(v.fault_thruster) for v in vehicles], dtype=np.int64)
        self.faults = np.array(  # (B, 6) as compiled.advance reads them
            [
                [
                    int(v.fault_kind),
                    v.fault_onset_s,
                    v.fault_loss,
                    v.fault_tau_s,
                    v.fault_period_s,
                    v.fault_duty,
                ]
                for v in vehicles
            ],
            dtype=float,
        )

        # ---- references: helix parameters per vehicle
        hx = [v.helix for v in vehicles]
        self.hx_cn = np.array([h.centre_north_m for h in hx])
        self.hx_ce = np.array([h.centre_east_m for h in hx])
        self.hx_R = np.array([h.radius_m for h in hx])
        self.hx_w = np.array([h.rate_rad_s for h in hx])
        self.hx_phase = np.array([h.phase_rad for h in hx])
        self.hx_z0 = np.array([h.start_depth_m for h in hx])
        self.hx_desc = np.array([h.descent_rate_m_s for h in hx])
        self.hx_t0 = np.array([h.start_time_s for h in hx])
        self.hx_dur = np.array([math.inf if h.duration_s is None else h.duration_s for h in hx])
        self.hx_psi = np.array([h.heading_rad for h in hx])

        # ---- initial state: η0 = η_d(0) + offset, ν0 = J(η0)⁻¹ η̇_d(0) (campaign.initial_state)
        x0 = np.empty((12, B))
        e0 = np.empty((6, B))
        for b, h in enumerate(hx):
            ref0 = h.reference(0.0)
            eta0 = ref0.eta_d + np.asarray(INITIAL_OFFSET)
            x0[:6, b] = eta0
            x0[6:, b] = np.linalg.solve(kinematics(eta0), ref0.eta_d_dot)
            e0[:, b] = eta0 - ref0.eta_d
        _wrap(e0)
        self.xb = np.ascontiguousarray(x0.T)  # (B, 12): each vehicle's state contiguous
        self.t = 0.0
        self.tick = 0
        self.t_plant = 0.0

        # ---- thrusters
        self.command = np.zeros((8, B))
        self.target = np.zeros((8, B))
        self.response_b = np.zeros((B, 8))

        # ---- controller constants from the scalar objects
        # PPATC's gains (ATC flies their adaptive part; for PID they size the unused PPATC state)
        g = self.gains if isinstance(self.gains, PPATCGains) else PPATCGains(funnel=funnel_for(spec))
        ad = g.adaptive
        fun = g.funnel
        self.atc_lam = np.array(ad.lam)[:, None]  # ATC: eq. (35)'s λ as given (no rule (viii) floor)
        pid = self.gains if isinstance(self.gains, PIDGains) else PIDGains()
        self.pid_kp_pos = np.array(pid.kp_pos)[:, None]
        self.pid_kp_vel = np.array(pid.kp_vel)[:, None]
        self.pid_ki_vel = np.array(pid.ki_vel)[:, None]
        self.pid_i_max = np.array(pid.i_max)[:, None]
        self.pid_ff = 1.0 if pid.accel_feedforward else 0.0
        self.integrator = np.zeros((6, B))
        loop = ControlLoop(loop_spec(spec), nominal.thruster.time_constant_s)
        self.comp = loop.compensator
        self.comp._factors(self.dt) if self.comp.active else None
        self.comp_alpha, self.comp_beta = self.comp._alpha, self.comp._beta
        self.state_delay = loop.spec.state_delay_ticks
        self.kappa = loop_gain_limit(loop.delay_ticks(self.dt), 0.5 * g.zoh_gain_limit)
        lam = np.array(ad.lam)
        np.maximum(lam, loop.spec.lambda_min, out=lam)  # rule (viii)
        self.lam = lam[:, None]
        self.k2 = np.array(ad.k2)[:, None]
        self.sigma = ad.sigma
        self.limit_k2 = g.limit_k2
        self.use_robust = g.use_robust_term
        self.use_rbf = g.use_rbf
        self.anti_windup = g.anti_windup
        self.tau_mu, self.gamma, self.mu_max = ad.tau_mu, ad.gamma, g.mu_max
        rbf = RbfNetwork(ad.rbf, per_dof("tau_w", ad.tau_w), ad.beta)  # as ATC and PPATC build it
        rbf.adapt(np.zeros(ad.rbf.n_nodes), np.zeros(6), self.dt)  # fills its decay and gain for dt
        self.rbf_c_scaled = rbf._c_scaled  # (7, 12)
        c = self.rbf_c_scaled
        # the centres are (j − 3)Δ·1 (rbf.RbfSpec.centres): each row one value, so c_j·x = c_j0 Σx
        self._centres_uniform = bool(np.all(c == c[:, :1]))
        self.rbf_c_sq = rbf._c_sq_scaled[:, None]
        self.rbf_inv2b2 = rbf._inv_two_b2
        self._rbf_c = np.ascontiguousarray(c[:, 0])  # the uniform case's c_j (rbf_exponent)
        self._rbf_c_sq = np.ascontiguousarray(self.rbf_c_sq[:, 0])
        self._rbf_sums = np.empty((2, B))
        self._rbf_arg = np.empty((c.shape[0], B))
        self._rbf_decay = np.ascontiguousarray(rbf._decay, dtype=float)  # (6,)
        self._rbf_gain = np.ascontiguousarray(rbf._gain, dtype=float)
        self.W = np.zeros((ad.rbf.n_nodes, 6, B))
        self.mu_hat = np.full(B, ad.mu0)
        self.mu_flown = np.full(B, math.nan)  # the μ̂ the last tick flew (the pipeline's TickResult.mu_hat)
        self.mu0 = ad.mu0
        self.tau_del = np.zeros((6, B))
        self.demand = np.zeros((6, B))
        self.saturated = np.zeros((6, B), dtype=bool)
        nominal_model = VehicleModel(nominal)
        self.nominal_params = nominal_model._kernel_params
        self.M_nom = compiled.csr(
            np.ascontiguousarray(nominal_model.M, dtype=float)
        )  # M, as csr_matvec takes it
        # the controller's funnel (per vehicle and DOF), the declared one (the yardstick's)
        self.f_rho_inf = np.array(fun.rho_inf)[:, None]
        self.f_k = np.array(fun.k)[:, None]
        self.f_delta = np.array(fun.delta)[:, None]
        self.f_rho0_min = np.array(fun.rho0_min)[:, None]
        self.t0 = np.zeros((6, B))
        self.rho0 = np.zeros((6, B))
        self.fa = np.zeros((6, B))
        self.fb = np.zeros((6, B))
        self.half_width = np.zeros((6, B))
        self.edge = np.zeros((6, B))
        self._engagement = Engagement(
            self.t0,
            self.rho0,
            self.fa,
            self.fb,
            self.half_width,
            self.edge,
            self.f_rho0_min,
            self.f_delta,
            fun.z_engage,
            fun.edge_margin,
        )
        self.events = np.zeros((6, B), dtype=np.int64)
        # funnel_terms' arguments laid flat (6·B entries, DOF-major): views of the arrays above,
        # which _engage updates in place, and the per-DOF constants repeated for every vehicle
        full = (6, B)
        self._lam_flat = np.ascontiguousarray(np.broadcast_to(self.lam, full)).reshape(-1)
        self._funnel_flat = tuple(
            a.reshape(-1)
            for a in (
                self.t0,
                self.rho0,
                np.ascontiguousarray(np.broadcast_to(self.f_rho_inf, full)),
                np.ascontiguousarray(np.broadcast_to(self.f_k, full)),
                self.fa,
                self.fb,
                self.half_width,
                self.edge,
            )
        )
        self._terms = np.empty((N_TERMS, 6 * B))
        self._outside = np.zeros(full, dtype=np.bool_)
        self.first_rearm = np.full(B, np.nan)
        rho0_decl = engaged_rho0(e0, fun.z_engage, self.f_rho0_min)
        self.decl_rho0 = rho0_decl
        # eq. (6)'s branch: every start is INITIAL_OFFSET off, outside the yardstick's tie band
        self.decl_lo, self.decl_hi = branch_bounds(np.broadcast_to(self.f_delta, e0.shape), e0)
        gap = np.maximum(rho0_decl - self.f_rho_inf, 1e-300) / (0.1 * self.f_rho_inf)
        wait = np.where(gap > 1.0, np.log(gap) / self.f_k, 0.0)
        self.t_conv = np.maximum(wait.max(axis=0), 0.0)

        # ---- allocator: the healthy layout of the scalar allocator
        alloc = ThrustAllocator.for_vehicle(nominal)
        self.alloc = alloc
        L = alloc._healthy
        self.L = L
        self.mv_P = _Sparse(L.P)
        self.mv_B = _Sparse(L.B)
        self.ring_eta = np.empty((self.d + 1, 6, B))
        self.ring_eta_dot = np.empty((self.d + 1, 6, B))

        # ---- streamed metrics
        self.outside = np.zeros(B, dtype=np.int64)
        self.first_out = np.full(B, np.nan)
        self.max_err = np.zeros((6, B))
        self.energy = np.zeros(B)
        self.sat_ticks = np.zeros(B, dtype=np.int64)
        self.last_e = np.zeros((6, B))
        self._rec: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # η, η_d, u per tick
        if cfg.record:
            self._rec = (
                np.empty((self.n_ticks, B, 6)),
                np.empty((self.n_ticks, B, 6)),
                np.empty((self.n_ticks, B, 8)),
            )
        self.watch: FaultWatch | None = None
        if cfg.detect:
            faults = [v.fault for v in vehicles]
            self.watch = FaultWatch(thr, self.tc, faults, [v.fault_thruster for v in vehicles])

    # ------------------------------------------------------------------ the current
    def _ensure_normals(self, k: int) -> None:
        """At least k unread normals per vehicle: when short, the unread ones are kept and a block
        of `_BLOCK` more drawn from each vehicle's generator (its stream in order, as
        `CurrentModel._normal` reads it)."""
        have = self._normals.shape[1] - self._next
        if have >= k:
            return
        fresh = np.empty((self.B, have + _BLOCK * (1 + k // _BLOCK)))
        fresh[:, :have] = self._normals[:, self._next :]
        for b, rng in enumerate(self._rngs):
            rng.standard_normal(out=fresh[b, have:])
        self._normals, self._next = fresh, 0

    def _clamp_scalar(self, v: float) -> float:
        bnd = self.current_cfg.bound_m_s
        return -bnd if v < -bnd else (bnd if v > bnd else v)

    def _advance_to(self, t: float) -> None:
        """Plant.advance_to for every vehicle (compiled.advance: the thrusters, the faults, eq. (1)
        by `kernels.rk4_step`, the current), after making sure the current's normals suffice."""
        self._ensure_normals(int((t - self.t_plant) / self.h + STEP_EPS) + 1)
        self._next = compiled.advance(  # type: ignore[call-arg]
            self.xb,
            self.response_b,
            np.ascontiguousarray(self.target.T),
            self.faults,
            self.f_idx,
            self.speed,
            self._normals,
            self._next,
            self._cur,
            self._cur2,
            self.B0,
            *self.truth_params,
            self.t_plant,
            t,
            self.h,
            self.tc,
            STEP_EPS,
        )
        self.t_plant = t
        if not math.isfinite(float(self.xb.sum())):  # a NaN or inf anywhere reaches the sum
            bad = np.flatnonzero(~np.isfinite(self.xb).all(axis=1))
            raise FloatingPointError(f"plant state of vehicle(s) {bad[:10].tolist()} non-finite by t = {t} s")

    # ------------------------------------------------------------------ the reference
    def _reference(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Helix.reference(t) for every vehicle (fixed heading): η_d, η̇_d, η̈_d, each (6, B)
        (`compiled.helix_references`)."""
        eta_d, dot, ddot = np.empty((6, self.B)), np.empty((6, self.B)), np.empty((6, self.B))
        compiled.helix_references(
            t,
            self.hx_cn,
            self.hx_ce,
            self.hx_R,
            self.hx_w,
            self.hx_phase,
            self.hx_z0,
            self.hx_desc,
            self.hx_t0,
            self.hx_dur,
            self.hx_psi,
            eta_d,
            dot,
            ddot,
        )
        return eta_d, dot, ddot

    # ------------------------------------------------------------------ the controller
    def _engage(self, t: float, e: np.ndarray, mask: np.ndarray) -> None:
        """Funnel.engage for the (DOF, vehicle) entries in mask."""
        self._engagement.engage(t, e, mask)

    def _funnel(self, t: float, e, e_dot, eta_d_ddot) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """r, s and R⁻¹L (eqs. 5, 10, 11, 13, 15) per (DOF, vehicle), each (6, B): the vehicle's own
        compiled `funnel_terms` (what `Funnel.evaluate` calls) in one call over all 6·B entries, its
        per-DOF arrays laid flat. An entry at its funnel's edge re-arms it (`Funnel.rearm`: counted,
        re-engaged at this instant) and the terms are evaluated again; an error that no funnel holds
        then is refused (the vehicle's funnel gives NaN there, and its controller no force)."""
        flat = self._funnel_flat
        args = (t, *flat, e.reshape(-1), e_dot.reshape(-1), eta_d_ddot.reshape(-1), self._lam_flat)
        out, outside = self._terms, self._outside
        if funnel_terms(*args, outside.reshape(-1), out):  # type: ignore[call-arg]
            self.events += outside
            hit = outside.any(axis=0)
            self.first_rearm = np.where(hit & np.isnan(self.first_rearm), t, self.first_rearm)
            self._engage(t, e, outside.copy())
            if funnel_terms(*args, outside.reshape(-1), out):  # type: ignore[call-arg]
                bad = np.flatnonzero(outside.any(axis=0))
                raise FloatingPointError(
                    f"error outside any funnel for vehicle(s) {bad[:10].tolist()} at t = {t} s"
                )
        shape = (6, self.B)
        return out[5].reshape(shape), out[6].reshape(shape), out[7].reshape(shape)

    def _errors(self, eta, eta_dot, eta_d, eta_d_dot) -> tuple[np.ndarray, np.ndarray]:
        """e (wrapped, predicted over the state's age: rule (vi), `ControlLoop.predict_error`), ė."""
        e = eta - eta_d
        _wrap(e)
        e_dot = eta_dot - eta_d_dot
        if self.state_delay:
            e += (self.state_delay * self.dt) * eta_dot
        return e, e_dot

    def _basis(self, e: np.ndarray, e_dot: np.ndarray) -> np.ndarray:
        """h(x) of the RBF network for x = [e; ė] (eq. 18), (7, B); its exponent by
        `compiled.rbf_exponent` where the centres allow (the paper's), numpy's exp on it."""
        if self._centres_uniform:
            arg = self._rbf_arg
            compiled.rbf_exponent(self._rbf_c, self._rbf_c_sq, self.rbf_inv2b2, e, e_dot, self._rbf_sums, arg)
            return np.exp(arg)
        x = np.concatenate([e, e_dot])  # (12, B)
        arg = _matvec(self.rbf_c_scaled, x) - (self.rbf_c_sq + self.rbf_inv2b2 * _rowsum(x * x))
        return np.exp(np.minimum(arg, 0.0))

    def _d_hat(self, h: np.ndarray) -> np.ndarray:
        """D̂ = Ŵᵀ h (eq. 19), accumulated over the nodes in order (`compiled.rbf_output`)."""
        d_hat = np.empty((6, self.B))
        compiled.rbf_output(self.W, h, d_hat)
        return d_hat

    def _adapt_rbf(self, h: np.ndarray, s: np.ndarray) -> None:
        """Ŵ ← Ŵ e^(−τ_w β dt) + h (1 − e^(−τ_w β dt))/β s (eqs. 21/36 exact over dt, `RbfNetwork.adapt`)."""
        compiled.rbf_adapt(self.W, h, self._rbf_gain, self._rbf_decay, np.ascontiguousarray(s, dtype=float))

    def _force(self, eta, eta_dot, a: np.ndarray, with_A: bool = True) -> np.ndarray:
        """τ_c for the η̈ = a asked: M_η (a − A) (eq. 14; PID: M_η a), through the lag
        compensator's (L2)/(L2') (rule (iv), `ControlLoop.demand`); kept as the demand."""
        tau_w = np.empty_like(a)
        compiled.earth_frame_force(
            np.ascontiguousarray(eta),
            np.ascontiguousarray(eta_dot),
            a,
            self.nominal_params,
            *self.M_nom,
            with_A,
            tau_w,
        )
        if self.comp.active:
            al, be = self.comp_alpha, self.comp_beta
            tau = ((be - al) * self.tau_del + (1.0 - be) * tau_w) / (1.0 - al)
        else:
            tau = tau_w
        if not np.isfinite(tau).all():
            bad = np.flatnonzero(~np.isfinite(tau).all(axis=0))
            raise FloatingPointError(
                f"{self.kind.value} produced a non-finite force for vehicle(s) {bad[:10].tolist()}"
            )
        self.demand[:] = tau
        return tau

    def _control_atc(self, eta, eta_dot, eta_d, eta_d_dot, eta_d_ddot) -> np.ndarray:
        """ATC.update for every vehicle (eqs. 35-37)."""
        dt = self.dt
        e, e_dot = self._errors(eta, eta_dot, eta_d, eta_d_dot)
        lam = self.atc_lam
        s_e = lam * e + e_dot
        s_norm = np.sqrt(_rowsum(s_e * s_e))
        h = self._basis(e, e_dot)
        mu = self.mu_flown = self.mu_hat
        robust = (mu * mu / (mu * s_norm + self.sigma)) * s_e  # rbf.robust_term
        a = eta_d_ddot - lam * e_dot - self._d_hat(h) - robust - self.k2 * s_e  # eq. (35)
        tau = self._force(eta, eta_dot, a)
        self._adapt_rbf(h, s_e)  # eq. (36), exact over dt
        decay = math.exp(-self.tau_mu * self.gamma * dt)  # eq. (37), rbf.adapt_bound
        self.mu_hat = decay * mu + (1.0 - decay) / self.gamma * s_norm
        return tau

    def _control_pid(self, eta, eta_dot, eta_d, eta_d_dot, eta_d_ddot) -> np.ndarray:
        """PID.update for every vehicle (autopilot/control/pid.py's cascade)."""
        e, e_dot = self._errors(eta, eta_dot, eta_d, eta_d_dot)
        vel_err = -(self.pid_kp_pos * e) - e_dot
        integ = np.clip(
            self.integrator + self.pid_ki_vel * vel_err * self.dt, -self.pid_i_max, self.pid_i_max
        )
        a = self.pid_ff * eta_d_ddot + self.pid_kp_vel * vel_err + integ
        tau = self._force(eta, eta_dot, a, with_A=False)
        self.integrator = integ
        self.mu_flown = np.zeros(self.B)  # the PID has no adaptive bound: the pipeline reports 0
        return tau

    def _control(self, t: float, eta, eta_dot, eta_d, eta_d_dot, eta_d_ddot) -> np.ndarray:
        """The configured controller's update for every vehicle: τ_c (6, B) for the allocator."""
        if self.kind is ControllerKind.ATC:
            return self._control_atc(eta, eta_dot, eta_d, eta_d_dot, eta_d_ddot)
        if self.kind is ControllerKind.PID:
            return self._control_pid(eta, eta_dot, eta_d, eta_d_dot, eta_d_ddot)
        return self._control_ppatc(t, eta, eta_dot, eta_d, eta_d_dot, eta_d_ddot)

    def _control_ppatc(self, t: float, eta, eta_dot, eta_d, eta_d_dot, eta_d_ddot) -> np.ndarray:
        """PPATC.update (ZOH-safe) for every vehicle: τ_c (6, B) handed to the allocator."""
        dt = self.dt
        e, e_dot = self._errors(eta, eta_dot, eta_d, eta_d_dot)
        r, s, r_inv_L = self._funnel(t, e, e_dot, eta_d_ddot)
        s_norm = np.sqrt(_rowsum(s * s))
        h = self._basis(e, e_dot)
        mu = self.mu_hat if self.use_robust else np.zeros(self.B)
        self.mu_flown = mu
        cap = self.kappa / (dt * r)  # rule (v)
        k2 = np.minimum(self.k2, cap) if self.limit_k2 else np.broadcast_to(self.k2, cap.shape)
        slope = (cap - k2).min(axis=0)  # rule (ii)
        on = (slope > 0.0) & (mu > 0.0)
        if on.any():
            with np.errstate(divide="ignore", invalid="ignore"):
                sig = np.maximum(self.sigma, mu * mu / slope)
                gain = mu * mu / (mu * s_norm + sig)
            robust = np.where(on, gain, 0.0) * s
        else:
            robust = np.zeros_like(s)
        d_hat = self._d_hat(h) if self.use_rbf else np.zeros_like(s)
        a = -r_inv_L - d_hat - robust - k2 * s  # eq. (20)
        tau = self._force(eta, eta_dot, a)  # τ = M_η (a − A), M_η = M J⁻¹
        s_adapt, s_adapt_norm = s, s_norm
        if self.anti_windup and self.saturated.any():  # rule (vii)
            s_adapt = np.where(self.saturated, 0.0, s)
            s_adapt_norm = np.sqrt(_rowsum(s_adapt * s_adapt))
        if self.use_rbf:  # eq. (21), exact over dt
            self._adapt_rbf(h, s_adapt)
        if self.use_robust:  # eq. (22), exact, projected (iii)
            decay = math.exp(-self.tau_mu * self.gamma * dt)
            mu_next = decay * mu + (1.0 - decay) / self.gamma * s_adapt_norm
            self.mu_hat = np.minimum(mu_next, self.mu_max)
        return tau

    def _reset_controller(self, t: float, eta: np.ndarray, eta_d: np.ndarray) -> None:
        """PPATC.reset at the first tick: funnel from the error (no prediction), Ŵ = 0, μ̂ = μ0."""
        e = eta - eta_d
        _wrap(e)
        self.events[:] = 0
        self._engage(t, e, np.ones_like(e, dtype=bool))
        self.W[:] = 0.0
        self.mu_hat[:] = self.mu0
        self.integrator[:] = 0.0
        self.tau_del[:] = 0.0
        self.demand[:] = 0.0
        self.saturated[:] = False

    # ------------------------------------------------------------------ the allocator
    def _allocate(self, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """ThrustAllocator.allocate (healthy layout) for every vehicle: thrust f (8, B), commands
        (8, B), achieved τ (6, B), and which vehicles were saturated (scaled)."""
        L, al = self.L, self.alloc
        f = self.mv_P(tau)
        hi, lo = al._hi, al._lo
        over = (f.max(axis=0) > hi) | (f.min(axis=0) < lo)
        scaled = np.zeros(self.B, dtype=bool)
        if over.any():
            idx = np.flatnonzero(over)
            ts = tau[:, idx]  # (6, m)
            G = len(al.priority)
            HG = _matvec(L.H_groups, ts).reshape(-1, G, idx.size)  # (F, G, m)
            slack = np.repeat(L.d[:, None], idx.size, axis=1)
            thr = 1e-10 * np.abs(ts).max(axis=0)
            scales = np.ones((G, idx.size))
            for g in range(G):
                den = HG[:, g]
                ratio = np.full_like(den, np.inf)
                np.divide(slack, den, out=ratio, where=den > thr)
                sg = ratio.min(axis=0)
                sg = np.where(sg >= ALLOC_ONE, 1.0, np.maximum(0.0, sg))
                scales[g] = sg
                slack -= sg * den
            sc = scales.min(axis=0) < 1.0
            tau_star = np.where(sc, ts * _matvec(al._groups, scales), ts)
            Y = (_matvec(L.cand_A, tau_star) + L.cand_c[:, None]).reshape(-1, L.n_cand, idx.size)
            n = al.n
            F = Y[:n]  # (n, C, m)
            excess = np.abs(F - al._mid).max(axis=0)  # (C, m)
            feasible = excess <= al._half_tol
            anyf = feasible.any(axis=0)
            if L.null_dim:
                norm2 = _rowsum(np.square(Y[n:]))
                norm2[~feasible] = np.inf
                best = np.where(anyf, norm2.argmin(axis=0), excess.argmin(axis=0))
            else:
                best = excess.argmin(axis=0)
            f[:, idx] = F[:, best, np.arange(idx.size)].clip(lo, hi)
            scaled[idx] = sc
        commands = al._pick(f * al._inv_fwd, f * al._inv_rev)
        achieved = self.mv_B(f)
        return f, commands, achieved, scaled

    # ------------------------------------------------------------------ one tick and a flight
    def step(self) -> None:
        """Tick i: truth → delayed state → PPATC → allocation → plant to t_(i+1) (campaign.fly)."""
        i, dt, d = self.tick, self.dt, self.d
        t = i * dt
        eta = self.xb.T[:6].copy()
        eta_dot = np.empty((6, self.B))
        compiled.earth_rates(self.xb, eta_dot)
        if i == 0:
            self.t_plant = 0.0
            for back in range(1, d + 1):
                self.ring_eta[-back % (d + 1)] = eta - (back * dt) * eta_dot
                self.ring_eta_dot[-back % (d + 1)] = eta_dot
        self.ring_eta[i % (d + 1)] = eta
        self.ring_eta_dot[i % (d + 1)] = eta_dot
        seen = (i - d) % (d + 1)
        s_eta, s_eta_dot = self.ring_eta[seen], self.ring_eta_dot[seen]
        eta_d, eta_d_dot, eta_d_ddot = self._reference(t)
        if i == 0:
            self._reset_controller(t, s_eta, eta_d)
        tau = self._control(t, s_eta, s_eta_dot, eta_d, eta_d_dot, eta_d_ddot)
        f, u, achieved, scaled = self._allocate(tau)
        # controller.actuated(achieved): the saturation flags and (L1)
        np.greater(
            np.abs(self.demand - achieved),
            SATURATION_TOLERANCE * (1.0 + np.abs(self.demand)),
            out=self.saturated,
        )
        if self.comp.active:
            a = self.comp_alpha
            self.tau_del *= a
            self.tau_del += (1.0 - a) * achieved
        else:
            self.tau_del[:] = achieved
        # thrusters: set_commands(u)
        np.clip(u, -1.0, 1.0, out=self.command)
        c = self.command
        self.target = np.where(c >= 0.0, c * self.max_fwd, c * self.max_rev)
        if self.tc == 0.0:
            self.response_b[:] = self.target.T
        if self.watch is not None:
            self.watch.tick(t, self.response_b, self.command, STEP_EPS * dt)
        self._metrics(t, eta, eta_d, f, scaled, u)
        if i + 1 < self.n_ticks:
            self._advance_to((i + 1) * dt)
        self.tick += 1

    def _metrics(self, t, eta, eta_d, f, scaled, u) -> None:
        e = eta - eta_d
        _wrap(e)
        rho = performance(t, self.decl_rho0, self.f_rho_inf, self.f_k)[0]  # the declared funnel, eq. (5)
        bad = ~((e > self.decl_lo * rho) & (e < self.decl_hi * rho))
        nbad = bad.sum(axis=0)
        self.outside += nbad
        self.first_out = np.where((nbad > 0) & np.isnan(self.first_out), t, self.first_out)
        after = t >= self.t_conv
        if after.any():
            np.maximum(self.max_err, np.where(after, np.abs(e), 0.0), out=self.max_err)
        self.energy += esc_power_W(f, self.spec_thr) * self.dt
        self.sat_ticks += scaled
        self.last_e = e
        if self._rec is not None:
            i = self.tick
            rec_eta, rec_eta_d, rec_u = self._rec
            rec_eta[i] = eta.T
            rec_eta_d[i] = eta_d.T
            rec_u[i] = u.T

    def run(self, progress=None) -> FleetResult:
        """Fly every tick of the configured duration; `progress(ticks_done)` called now and then."""
        every = max(1, self.n_ticks // 100)
        while self.tick < self.n_ticks:
            self.step()
            if progress is not None and self.tick % every == 0:
                progress(self.tick)
        return self.result()

    def result(self) -> FleetResult:
        conv = self.t_conv
        never = (self.tick - 1) * self.dt < conv
        max_err = self.max_err.T.copy()
        max_err[never] = np.nan
        return FleetResult(
            t_end=(self.tick - 1) * self.dt,
            ticks=self.tick,
            outside=self.outside.copy(),
            rearms=self.events.sum(axis=0),
            first_violation_s=np.fmin(self.first_out, self.first_rearm),
            max_error_after_convergence=max_err,
            final_error=self.last_e.T.copy(),
            energy_J=self.energy.copy(),
            saturated_ticks=self.sat_ticks.copy(),
            mu_hat=self.mu_flown.copy(),
            t_converged=conv.copy(),
            **self._detection(),
            eta=None if self._rec is None else self._rec[0],
            eta_d=None if self._rec is None else self._rec[1],
            u=None if self._rec is None else self._rec[2],
        )

    def _detection(self) -> dict:
        if self.watch is None:
            return {}
        detected, delay, false_alarm = self.watch.result()
        return {"fault_detected": detected, "detection_delay_s": delay, "false_alarm": false_alarm}


def fly_fleet(vehicles: list[VehicleSpec], config: FleetConfig | None = None, progress=None) -> FleetResult:
    """All vehicles in one batch over the configured flight."""
    return FleetKernel(vehicles, config).run(progress)
