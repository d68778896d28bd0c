"""The minimum-energy reach as a small nonlinear program on the spline's control points.

Decision variables z = (X, T): the free (interior) control points X [rad], (n_free, n), of
:mod:`policy_runtime.energy_plan.spline` and the duration T [s]. At M + 1 nodes s_m of
normalised time (Simpson's rule, M even), with q = B0 P, dq = B1 P / T, ddq = B2 P / T^2:

- objective: E(z) = T sum_m w_m P(tau_m, dq_m) [J], P the identified power model's absolute
  power (paper eq:power, all five terms, no eq:delta_tau baseline; |x| smoothed as
  sqrt(x^2 + eps^2) - eps, exact at rest), tau_m = RNEA(q_m, dq_m, ddq_m) of the arm model
  (Pinocchio, the same model as ``ArmModel.rnea``), except the mechanical term tau . dq,
  whose integral is exactly the arm's energy change between the ends (:data:`EXACT_MECHANICAL`);
- torque limits at the nodes: |tau_m| <= (1 - margin) tau_max;
- speed limits on the derivative's control points (convex hull: a bound for every t):
  |D P| <= (1 - margin) dq_max T, linear in z;
- joint limits as bounds on X (convex hull again);
- clearance at the nodes (with a collision model): the closest pair d_m >= d_min, and the
  runtime guard's approach rule d_m + L grad d_m . dq_m >= d_guard (``safety.proximity``:
  a closing speed v predicts d - v L), grad d from the witness points of the closest pair.

The gradients are analytic: Pinocchio's RNEA derivatives and the witness points' Jacobians
(``tests/test_energy_plan.py`` checks them by finite differences).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from arm import ArmModel
from arm.collision import CollisionModel
from policy_runtime.energy_plan.spline import FIXED_PER_END, SplineBasis, boundary_points
from power import PowerModel
from safety.admission import PATH_START_SLACK_M


#: Pairs farther than this get no clearance gradient [m] (chosen: 0.06 m: the clearance
#: rows bind below the 15 + 8 mm clearance). A pair's approach row is evaluated, in
#: addition, wherever it could bind at the node's speed: within the guard's margin plus the
#: lookahead times the fastest the pair can close at that joint speed
#: (``CollisionModel.motion_bounds`` . |dq|). A fixed 6 cm (closing speeds up to 0.47 m/s)
#: missed the hand closing on the hip at 0.6-1.1 m/s from 7-11 cm on issue 10's randomised
#: plant (``g1reach robustness --controller min_energy --conditions combined``).
ACTIVATION_M = 0.06
#: Beyond ``ACTIVATION_M``, a pair's approach row gets its gradient only while its predicted
#: distance is within this of the bound [m], so a row that could bind after the next SQP step
#: is linearised before it; farther ones carry their value without a gradient (chosen: 2 cm;
#: measured: the same plans, energy equal to 1e-9 J, as every pair within the motion bound on
#: 21 envelope reaches from home, with 18k instead of 95k pair gradients).
APPROACH_BAND_M = 0.02
#: Time step of the closing speed's forward difference [s] (0.1 ms: at the 2.5 rad/s speed
#: limit the arm moves well under 1 mm, so the error from the distance's curvature is small
#: against the 2 cm band it is compared with; estimated, not measured).
CLOSING_FD_STEP_S = 1e-4
#: A reach that starts closer to the body than the plan's bounds may come no closer than its
#: start less 1 mm, at first: the bounds ease back to the full ones over this fraction of the
#: plan [-] (chosen: a quarter. Measured on issue 10's randomised plant with the body, 240
#: targets through admission, 208 admitted: with the relaxed bound over the whole plan 4
#: stopped for ``collision_imminent``, two that started 16 and 22 mm from the hip and moved
#: along it; eased at the start 3; eased at both ends 7, five of them plans found infeasible
#: and run on min-jerk's path. A goal closer than the bounds keeps the relaxed bound.)
END_RAMP = 0.25
#: A node's pair distances are all read again (and its reference renewed) where more than
#: this fraction of the pairs could be within their bound [-] (chosen: a quarter; reading
#: one back costs ~0.5 us, the bound's test of all 55 pairs ~3 us: measured, this 2-core Xeon).
REREAD_FRACTION = 0.25

#: A start slower than this in every joint is taken at rest by the energy estimates of
#: :meth:`MinEnergyProblem.energy_at_durations` [rad/s] (the duration scan and the goal
#: posture's score; the plan starts at the measured speed). Chosen: the settle detector's
#: still arm (``policy_runtime.settle.SETTLE_SPEED_RAD_S``, 0.05 rad/s), so a reach from a
#: settled arm gets the at-rest split (a holding arm on MuJoCo measures 2-5 mrad/s, and any
#: nonzero speed cost the service's goal choice 2.4x its time: 21 -> 50 ms per reach on 60
#: envelope targets, 2026-12-22, this AMD EPYC VM). Measured on 60 envelope reaches from
#: home (``straight_estimate`` at rest against the exact one, the start speed's largest
#: joint at 0.05 rad/s): 0.11 % of the estimate in the median, 0.40 % p95, 0.71 % at most,
#: against the 2 % margin by which goal postures are compared
#: (``GoalPostureOptions.min_saving``).
ESTIMATE_REST_SPEED_RAD_S = 0.05
#: The objective's mechanical term a tau . dq (eq:power; a = 1 for every joint of the
#: identified model) taken exactly: for a rigid body its integral is the arm's change of
#: kinetic plus potential energy, E_goal - E_start (Pinocchio's ``computePotentialEnergy``,
#: ``computeKineticEnergy``), a constant between the reach's fixed ends; integrated at the
#: nodes with the other terms (Simpson's rule) it is not, and the SQP's Gauss-Newton curvature,
#: which leaves it out, then models an objective that is not the one it steps on. Measured
#: (27 service reaches from home on the nominal MuJoCo plant, 12 iterations, this AMD EPYC VM,
#: 2026-12-22): energy to settled 17.485 -> 17.389 J, plan time 98 -> 73 ms; the integral of
#: tau . dq along five plans at 20 000 points equals E_goal - E_start to 1e-6 J.
#: Models with another a keep the node sum.
EXACT_MECHANICAL = True


def simpson_weights(intervals: int) -> np.ndarray:
    """Composite Simpson weights on [0, 1] for ``intervals`` (even) intervals [-], sum 1."""
    if intervals < 2 or intervals % 2:
        raise ValueError(f"Simpson's rule needs an even number of intervals >= 2, got {intervals}")
    w = np.ones(intervals + 1)
    w[1:-1:2], w[2:-1:2] = 4.0, 2.0
    return w / (3.0 * intervals)


def _smooth_abs(x: np.ndarray, eps: float) -> tuple[np.ndarray, np.ndarray]:
    """(sqrt(x^2 + eps^2) - eps, its derivative)."""
    r = np.sqrt(x * x + eps * eps)
    return r - eps, x / r


@dataclass(frozen=True)
class Boundary:
    """The reach's ends: start q0 [rad], dq0 [rad/s] (measured; ddq0 = 0), goal at rest [rad]."""

    q0_rad: np.ndarray
    dq0_rad_s: np.ndarray
    q_goal_rad: np.ndarray


@dataclass(frozen=True)
class Evaluation:
    """Everything at one z (cached by the problem). Shapes: M1 = M + 1 nodes, n joints, F free points.

    Attributes: q, dq, ddq (M1, n); tau (M1, n); energy_j; grad (F n + 1,);
    tau_jac (M1, n, F n + 1): d tau / d z; hessian (F n + 1, F n + 1): the Gauss-Newton
    curvature of the energy (below); clear_d (M1,) closest distances [m] (inf without a
    collision model); clear_jac (M1, F n + 1); approach (M1,) d + L grad d . dq [m]; approach_jac.
    """

    q: np.ndarray
    dq: np.ndarray
    ddq: np.ndarray
    tau: np.ndarray
    energy_j: float
    grad: np.ndarray
    tau_jac: np.ndarray
    clear_d: np.ndarray
    clear_jac: np.ndarray
    approach: np.ndarray
    approach_jac: np.ndarray
    pairs: np.ndarray
    hessian: np.ndarray | None = None


class MinEnergyProblem:
    """One reach's program (boundary, duration bounds, scene): built per plan, cheap.

    Args:
        arm, power: the arm and the identified power model.
        basis: the spline basis at the nodes.
        boundary: :class:`Boundary`.
        abs_smoothing_rad_s: eps of the smoothed |dq| [rad/s].
        collision: the body and the scene (None: no clearance rows).
        clearance_m: d_min [m]; guard_margin_m, guard_lookahead_s: the approach rule's [m], [s]
            (``clearance_m`` and ``guard_margin_m`` then hold the bound of every node, eased
            after a start that is closer than them: :data:`END_RAMP`).
        activation_m: nodes whose closest pair is farther than this get no gradient (their
            rows are inactive by a wide margin) [m].
    """

    def __init__(self, arm: ArmModel, power: PowerModel, basis: SplineBasis, boundary: Boundary,
                 abs_smoothing_rad_s: float, collision: CollisionModel | None = None, clearance_m: float = 0.0,
                 guard_margin_m: float = 0.0, guard_lookahead_s: float = 0.0, activation_m: float = ACTIVATION_M) -> None:
        self.arm, self.power, self.basis, self.boundary = arm, power, basis, boundary
        self.n = len(arm.joint_names)
        self.n_free = basis.n_ctrl - 2 * FIXED_PER_END
        self.eps = float(abs_smoothing_rad_s)
        self.collision = collision
        self.clearance_m, self.guard_margin_m, self.guard_lookahead_s = clearance_m, guard_margin_m, guard_lookahead_s
        self.activation_m = activation_m
        self.start_distance_m = np.inf
        if collision is not None and len(collision.pair_names):
            # as admission's path check: an arm that starts closer than the margin may come no
            # closer than its start (less 1 mm, ``safety.admission.PATH_START_SLACK_M``)
            # (and one whose goal is closer, which admission has refused already, no closer than it)
            # -- at first: the bound eases back to the full one over END_RAMP of the plan, so a
            # reach that starts beside the body leaves it before it travels
            self.start_distance_m = float(np.min(collision.distances(boundary.q0_rad)))
            goal_m = float(np.min(collision.distances(boundary.q_goal_rad)))
            self.clearance_m = self.eased_bound(clearance_m, self.start_distance_m, goal_m, np.asarray(basis.s, float))
            self.guard_margin_m = self.eased_bound(guard_margin_m, self.start_distance_m, goal_m, np.asarray(basis.s, float))
            #: per pair and joint, the fastest the pair's distance changes [m/rad], (pairs, 7)
            self._motion_bounds = collision.motion_bounds()
            #: per pair, the parent joints of its two geometries (0: the fixed body)
            objs = collision.geometry.geometryObjects
            self._pair_joints = [(int(objs[cp.first].parentJoint), int(objs[cp.second].parentJoint))
                                 for cp in collision.geometry.collisionPairs]
        self.w = simpson_weights(len(basis.s) - 1)
        p = power.params
        self._a, self._b, self._c, self._d = (np.asarray(v, float) for v in (p.a, p.b, p.c, p.d))
        e = np.asarray(p.e, float)
        self._e_sym = e + e.T
        self._e = e
        self._model, self._data = arm.model, arm.model.createData()
        #: the mechanical term's integral, exactly (:data:`EXACT_MECHANICAL`): the arm's energy
        #: change E_goal - E_start [J] (None: integrated at the nodes with the others)
        self._mechanical_j = None
        self._start_kinetic_j = 0.0  # the start's kinetic energy [J] (taken at rest: energy_at_durations)
        self._no_mechanical = np.zeros_like(self._a)
        if EXACT_MECHANICAL and np.all(self._a == 1.0):
            q0, dq0 = np.asarray(boundary.q0_rad, float), np.asarray(boundary.dq0_rad_s, float)
            pe0 = pin.computePotentialEnergy(self._model, self._data, q0)
            ke0 = pin.computeKineticEnergy(self._model, self._data, q0, dq0)
            pe1 = pin.computePotentialEnergy(self._model, self._data, np.asarray(boundary.q_goal_rad, float))
            self._mechanical_j = float(pe1 - pe0 - ke0)
            self._start_kinetic_j = float(ke0)
        B0, B1, B2 = basis.B
        f = slice(FIXED_PER_END, basis.n_ctrl - FIXED_PER_END)
        self._Bf = (B0[:, f], B1[:, f], B2[:, f])
        self._Bs = (B0[:, :FIXED_PER_END], B1[:, :FIXED_PER_END], B2[:, :FIXED_PER_END])
        self._B = (B0, B1, B2)
        self._cache: tuple[bytes, Evaluation] | None = None
        self._upper = np.triu(np.ones((self.n, self.n), dtype=bool))[None]
        self._eye = np.eye(self.n)
        if collision is not None:
            self._cmodel, self._cdata = collision.model, collision.model.createData()
            # a second kinematic and geometry state for the closing speeds' forward difference,
            # so the witness points at the node stay where they are
            self._fd_data, self._fd_geometry_data = collision.model.createData(), pin.GeometryData(collision.geometry)
            #: per node, every pair's distance [m] at a reference configuration [rad] (``_pair_distances``)
            self._distance_ref: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    # -------------------------------------------------------------- variables
    @property
    def size(self) -> int:
        return self.n_free * self.n + 1

    def control_points(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(P (n_ctrl, n) [rad], dP/dT (n_ctrl, n)) at z."""
        T = float(z[-1])
        X = z[:-1].reshape(self.n_free, self.n)
        b = self.boundary
        start, end = boundary_points(self.basis, b.q0_rad, b.dq0_rad_s, b.q_goal_rad, T)
        dstart = self.basis.start_map[:, 1:2] * b.dq0_rad_s[None, :]  # d start / dT
        P = np.vstack([start, X, end])
        dP = np.zeros_like(P)
        dP[:FIXED_PER_END] = dstart
        return P, dP

    def pack(self, X: np.ndarray, duration_s: float) -> np.ndarray:
        return np.concatenate([np.asarray(X, float).ravel(), [float(duration_s)]])

    # -------------------------------------------------------------- evaluation
    def evaluate(self, z: np.ndarray) -> Evaluation:
        key = np.asarray(z, float).tobytes()
        if self._cache is not None and self._cache[0] == key:
            return self._cache[1]
        ev = self._evaluate(np.asarray(z, float))
        self._cache = (key, ev)
        return ev

    def evaluate_energy(self, z: np.ndarray) -> tuple[float, float]:
        """(energy [J], largest |tau| / tau_limit [-] at the nodes) at z: the objective alone,
        without derivatives or clearances (a few times cheaper than :meth:`evaluate`)."""
        z = np.asarray(z, float)
        T = float(z[-1])
        P, _ = self.control_points(z)
        B0, B1, B2 = self._B
        q, dq, ddq = B0 @ P, (B1 @ P) / T, (B2 @ P) / T ** 2
        model, data = self._model, self._data
        tau = np.array([pin.rnea(model, data, q[m], dq[m], ddq[m]) for m in range(len(self.w))])
        if self._mechanical_j is None:
            energy_j = T * float(self.w @ self._power_w(tau, dq, _smooth_abs(dq, self.eps)[0]))
        else:
            energy_j = T * float(self.w @ self._power_w(tau, dq, _smooth_abs(dq, self.eps)[0], self._no_mechanical)) \
                + self._mechanical_j
        return energy_j, float(np.max(np.abs(tau) / self.arm.torque_limit_nm))

    def energy_at_durations(self, X: np.ndarray, durations_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`evaluate_energy` of the free control points ``X`` [rad] at every duration of
        ``durations_s`` [s]: (energies [J], largest |tau| / tau_limit [-]), one each. Where
        the reach starts at rest the control points do not depend on T, and the inverse
        dynamics split exactly: with v = B1 P and a = B2 P, tau(T) = (RNEA(q, v, a) - g(q)) / T^2
        + g(q) (the inertial term is linear in the acceleration a / T^2, the Coriolis and
        centrifugal one quadratic in the speed v / T): one RNEA pass serves every duration.
        A start slower than :data:`ESTIMATE_REST_SPEED_RAD_S` is taken at rest here (an arm
        holding still measures a few mrad/s); from motion, one :meth:`evaluate_energy` per
        duration. This is an estimate (the duration scan's, the goal posture's score): the
        plan itself starts at the measured speed."""
        Ts = np.asarray(durations_s, float)
        b = self.boundary
        if np.max(np.abs(b.dq0_rad_s)) > ESTIMATE_REST_SPEED_RAD_S:
            out = [self.evaluate_energy(self.pack(X, T)) for T in Ts]
            return np.array([e for e, _ in out]), np.array([r for _, r in out])
        # at rest, or as good as (ESTIMATE_REST_SPEED_RAD_S): the start's control points at dq0 = 0
        start, end = boundary_points(self.basis, b.q0_rad, np.zeros_like(b.q0_rad), b.q_goal_rad, 1.0)
        P = np.vstack([start, np.asarray(X, float), end])
        B0, B1, B2 = self._B
        q, v, acc = B0 @ P, B1 @ P, B2 @ P
        model, data = self._model, self._data
        g = np.array([pin.computeGeneralizedGravity(model, data, q[m]) for m in range(len(self.w))])
        inertial = np.array([pin.rnea(model, data, q[m], v[m], acc[m]) for m in range(len(self.w))]) - g
        tau = inertial[None] / (Ts ** 2)[:, None, None] + g[None]  # (durations, nodes, joints)
        dq = v[None] / Ts[:, None, None]
        psi = _smooth_abs(dq, self.eps)[0]
        a, b_, c, d = self._a, self._b, self._c, self._d
        if self._mechanical_j is not None:
            a = self._no_mechanical
        power_w = ((a * tau * dq + b_ * tau * tau + c * psi + d * dq * dq).sum(axis=2)
                   + np.einsum("kmi,ij,kmj->km", psi, self._e, psi))
        # (taken at rest: the potential energy's change alone)
        energy_j = Ts * (power_w @ self.w) + (0.0 if self._mechanical_j is None else
                                              self._mechanical_j + self._start_kinetic_j)
        return energy_j, np.max(np.abs(tau) / self.arm.torque_limit_nm, axis=(1, 2))

    def _power_w(self, tau: np.ndarray, dq: np.ndarray, psi: np.ndarray, a: np.ndarray | None = None) -> np.ndarray:
        """The absolute power [W] at every node from the torques [N m], speeds [rad/s] and
        smoothed |speeds| ``psi`` [rad/s], (M + 1, n) each: eq:power's five terms (``a``: the
        mechanical term's coefficients, None: the model's)."""
        b, c, d = self._b, self._c, self._d
        a = self._a if a is None else a
        return ((a * tau * dq + b * tau * tau + c * psi + d * dq * dq).sum(axis=1)
                + np.einsum("mi,ij,mj->m", psi, self._e, psi))

    def _evaluate(self, z: np.ndarray) -> Evaluation:
        n, F, T = self.n, self.n_free, float(z[-1])
        P, dP = self.control_points(z)
        B0, B1, B2 = self._B
        Q0, Q1, Q2 = B0 @ P, B1 @ P, B2 @ P
        q, dq, ddq = Q0, Q1 / T, Q2 / T ** 2
        # d/dT of q, dq, ddq (the start's control points move with T when dq0 != 0)
        q_T = B0 @ dP
        dq_T = (B1 @ dP) / T - Q1 / T ** 2
        ddq_T = (B2 @ dP) / T ** 2 - 2.0 * Q2 / T ** 3
        M1 = len(self.w)
        tau = np.empty((M1, n))
        Jq, Jv, Ja = np.empty((M1, n, n)), np.empty((M1, n, n)), np.empty((M1, n, n))
        model, data = self._model, self._data
        for m in range(M1):
            pin.computeRNEADerivatives(model, data, q[m], dq[m], ddq[m])  # also data.tau (the RNEA)
            tau[m], Jq[m], Jv[m], Ja[m] = data.tau, data.dtau_dq, data.dtau_dv, data.M
        # the mass matrix is guaranteed in its upper triangle only (Pinocchio's convention)
        Ja = np.where(self._upper, Ja, Ja.transpose(0, 2, 1))
        # power and its partials
        a, b, c, d = self._a, self._b, self._c, self._d
        psi, dpsi = _smooth_abs(dq, self.eps)
        w = self.w
        if self._mechanical_j is not None:  # the mechanical term exactly: the arm's energy change
            a = self._no_mechanical
            power_w = self._power_w(tau, dq, psi, a)
            energy = T * float(w @ power_w) + self._mechanical_j
        else:
            power_w = self._power_w(tau, dq, psi)
            energy = T * float(w @ power_w)
        g_tau = a * dq + 2.0 * b * tau
        g_v = a * tau + c * dpsi + 2.0 * d * dq + dpsi * (psi @ self._e_sym)
        GQ = np.einsum("mij,mi->mj", Jq, g_tau)
        GV = np.einsum("mij,mi->mj", Jv, g_tau) + g_v
        GA = np.einsum("mij,mi->mj", Ja, g_tau)
        B0f, B1f, B2f = self._Bf
        gX = T * (B0f.T @ (w[:, None] * GQ)) + B1f.T @ (w[:, None] * GV) + (B2f.T @ (w[:, None] * GA)) / T
        gT = float(w @ power_w) + T * float(np.sum(w[:, None] * (GQ * q_T + GV * dq_T + GA * ddq_T)))
        grad = np.concatenate([gX.ravel(), [gT]])
        # torque Jacobian d tau[m, i] / d z
        tau_jac = np.empty((M1, n, F * n + 1))
        # d tau[m, i] / d X[k, j] = Jq[m, i, j] B0f[m, k] + Jv B1f / T + Ja B2f / T^2 (broadcast products)
        tau_jac[:, :, :-1] = (Jq[:, :, None, :] * B0f[:, None, :, None] + Jv[:, :, None, :] * (B1f / T)[:, None, :, None]
                              + Ja[:, :, None, :] * (B2f / T ** 2)[:, None, :, None]).reshape(M1, n, F * n)
        tau_jac[:, :, -1] = (np.einsum("mij,mj->mi", Jq, q_T) + np.einsum("mij,mj->mi", Jv, dq_T)
                             + np.einsum("mij,mj->mi", Ja, ddq_T))
        # Gauss-Newton curvature: E is T sum_m w_m [b tau^2 + d dq^2 + c psi(dq) + pairs] plus
        # the mechanical term, whose integral is the change of the arm's energy (constant
        # between fixed ends when a = 1, and taken so: EXACT_MECHANICAL): curvature T w (2 b)
        # along d tau / dz and T w (2 d + c psi'' + psi'' (E psi)) along d dq / dz (the pair
        # terms' cross curvature dropped)
        r = np.sqrt(dq * dq + self.eps * self.eps)
        d2psi = self.eps ** 2 / r ** 3
        v_jac = np.zeros((M1, n, F * n + 1))
        v_jac[:, :, :-1] = ((B1f / T)[:, None, :, None] * self._eye[None, :, None, :]).reshape(M1, n, F * n)
        v_jac[:, :, -1] = dq_T
        w_tau = (T * w[:, None] * 2.0 * b).reshape(-1)
        w_v = (T * w[:, None] * (2.0 * d + c * d2psi + d2psi * (psi @ self._e_sym))).reshape(-1)
        Jt, Jvv = tau_jac.reshape(M1 * n, -1), v_jac.reshape(M1 * n, -1)
        hessian = Jt.T @ (w_tau[:, None] * Jt) + Jvv.T @ (w_v[:, None] * Jvv)
        clear_d = np.full(M1, np.inf)
        clear_jac = np.zeros((M1, F * n + 1))
        approach = np.full(M1, np.inf)
        approach_jac = np.zeros((M1, F * n + 1))
        pairs = np.full(M1, -1)
        # per node, the gradient [m/rad] of the clearance row's and of the approach row's pair
        # (zero where the row has none): the rows' Jacobians are assembled after the nodes
        g_clear, g_approach = np.zeros((M1, n)), np.zeros((M1, n))
        if self.collision is not None and len(self.collision.pair_names):
            L = self.guard_lookahead_s
            # per node and pair: the farthest a pair can bind at the node's speed [m], (M1, pairs)
            reach_all = self.guard_margin_m[:, None] + L * (np.abs(dq) @ self._motion_bounds.T)
            reach_max = np.maximum(self.activation_m, reach_all.max(axis=1))
            for m in range(M1):
                dist, k = self.closest_distance(q[m])
                clear_d[m], pairs[m] = dist, k
                # every pair within reach: the guard's approach rule holds per pair
                # (``safety.admission.check_path``), the closest is not always the fastest closing;
                # a pair can bind only within the margin plus L times its fastest closing
                reach = reach_all[m]
                if dist > reach_max[m]:  # no pair can bind: no gradient
                    approach[m] = dist
                    continue
                D = self._pair_distances(m, q[m], np.maximum(reach, self.activation_m))
                base = D <= self.activation_m
                extra = (D <= reach) & ~base
                inactive_value = dist
                if extra.any():
                    # beyond the activation distance only the pairs whose predicted distance (their
                    # closing speed by a forward difference along dq) is near the bound
                    idx = np.flatnonzero(extra)
                    pred_fd = D[idx] - L * np.maximum(self._closing_fd(D[idx], idx, q[m], dq[m]), 0.0)
                    extra[idx[pred_fd > self.guard_margin_m[m] + APPROACH_BAND_M]] = False
                    inactive_value = min(dist, float(pred_fd.min()))
                near = np.flatnonzero(base | extra)
                if not len(near):  # inactive by a wide margin: no gradient needed
                    approach[m] = inactive_value
                    continue
                J = self._witness_jacobians(q[m])
                grads = {int(j): self._pair_gradient(int(j), J) for j in near}
                if dist <= self.activation_m:
                    g_clear[m] = grads[k]
                pred = {j: float(D[j] + L * (g @ dq[m])) for j, g in grads.items()}
                ja = min(pred, key=pred.get)
                approach[m] = pred[ja]
                g_approach[m] = grads[ja]
            # d row / d X[f, j] = B0f[m, f] g[m, j] (+ L B1f[m, f] / T g[m, j] for the approach's
            # speed term); d row / dT through the start's T-dependence and the speed's 1 / T
            clear_jac[:, :-1] = (B0f[:, :, None] * g_clear[:, None, :]).reshape(M1, F * n)
            clear_jac[:, -1] = np.einsum("mj,mj->m", g_clear, q_T)
            approach_jac[:, :-1] = ((B0f[:, :, None] * g_approach[:, None, :]).reshape(M1, F * n)
                                    + L * (B1f[:, :, None] * g_approach[:, None, :]).reshape(M1, F * n) / T)
            approach_jac[:, -1] = np.einsum("mj,mj->m", g_approach, q_T) + L * np.einsum("mj,mj->m", g_approach, dq_T)
        return Evaluation(q, dq, ddq, tau, energy, grad, tau_jac, clear_d, clear_jac, approach, approach_jac, pairs,
                          hessian)

    @staticmethod
    def eased_bound(full_m: float, start_m: float, goal_m: float, s: np.ndarray) -> np.ndarray:
        """The bound at every node (normalised times ``s``) [m]: ``full_m``, except after a start
        closer than it (``start_m`` [m]), where it is the start's distance less
        ``PATH_START_SLACK_M`` and rises to ``full_m`` as (s / END_RAMP)^2 (at rest there), and
        everywhere no more than the goal's distance (``goal_m`` [m]) less the slack."""
        low = start_m - PATH_START_SLACK_M
        bound = np.full(len(s), float(full_m))
        if low < full_m:
            bound = np.minimum(bound, low + (full_m - low) * np.minimum(1.0, s / END_RAMP) ** 2)
        return np.minimum(bound, goal_m - PATH_START_SLACK_M)

    def closest_distance(self, q_left_rad: np.ndarray) -> tuple[float, int]:
        """The closest pair's signed distance [m] and index at ``q_left_rad`` [rad] (7,)."""
        col = self.collision
        qf = col.configuration(q_left_rad)
        k = int(pin.computeDistances(self._cmodel, self._cdata, col.geometry, col.geometry_data, qf))
        return float(col.geometry_data.distanceResults[k].min_distance), k

    def _closing_fd(self, d_m: np.ndarray, pairs: np.ndarray, q_left_rad: np.ndarray,
                    dq_left_rad_s: np.ndarray) -> np.ndarray:
        """The closing speed [m/s] of the collision pairs ``pairs`` (indices; ``d_m`` [m] apart
        at ``q_left_rad``) moving at ``dq_left_rad_s``, by a forward difference over
        :data:`CLOSING_FD_STEP_S` (in a state of its own: the node's witness points stay)."""
        col = self.collision
        qf = col.configuration(q_left_rad + CLOSING_FD_STEP_S * dq_left_rad_s)
        gd = self._fd_geometry_data
        pin.updateGeometryPlacements(self._cmodel, self._fd_data, col.geometry, gd, qf)
        d1 = np.fromiter((pin.computeDistance(col.geometry, gd, int(j)).min_distance for j in pairs), float, len(pairs))
        return (d_m - d1) / CLOSING_FD_STEP_S

    def _pair_distances(self, node: int, q_left_rad: np.ndarray, within_m: np.ndarray) -> np.ndarray:
        """The signed distance [m] of every pair that may be within ``within_m`` [m] (per pair)
        at ``q_left_rad`` (of the last :meth:`closest_distance`, there), inf for the others.

        Reading a distance back from Pinocchio costs more than computing it (a Python object
        per pair): only the pairs whose distance can be within their bound are read. A pair's
        distance moves at most ``motion_bounds . |q - q_ref|`` from the one read at the node's
        reference configuration (``CollisionModel.motion_bounds``: a Lipschitz bound, not an
        estimate), so a pair whose lower bound is beyond ``within_m`` is farther, exactly as if
        it had been read. Every pair is read, and the node's reference renewed, where more than
        :data:`REREAD_FRACTION` of them would be."""
        res = self.collision.geometry_data.distanceResults
        ref = self._distance_ref.get(node)
        if ref is not None:
            D_ref, q_ref = ref
            near = np.flatnonzero(D_ref - self._motion_bounds @ np.abs(q_left_rad - q_ref) <= within_m)
            if len(near) <= REREAD_FRACTION * len(res):
                D = np.full(len(res), np.inf)
                for j in near:
                    D[j] = res[int(j)].min_distance
                return D
        D = np.fromiter((r.min_distance for r in res), float, len(res))
        self._distance_ref[node] = (D, np.array(q_left_rad, float))
        return D

    def _witness_jacobians(self, q_left_rad: np.ndarray) -> dict:
        """Joint Jacobians of the collision model at ``q_left_rad`` (per parent joint, lazily)."""
        pin.computeJointJacobians(self._cmodel, self._cdata, self.collision.configuration(q_left_rad))
        return {}

    def _pair_gradient(self, k: int, cache: dict) -> np.ndarray:
        """Gradient of pair ``k``'s distance in the left arm's joints [m/rad] (7,) from its
        witness points (after :meth:`closest_distance` and :meth:`_witness_jacobians` at the
        same configuration): the points' Jacobians along the pair's normal."""
        model, data = self._cmodel, self._cdata
        res = self.collision.geometry_data.distanceResults[k]
        n0, n1, n2 = (float(v) for v in res.normal)
        grad = np.zeros(model.nv)
        j1, j2 = self._pair_joints[k]
        for jid, point, sign in ((j1, res.getNearestPoint1() if j1 else None, -1.0),
                                 (j2, res.getNearestPoint2() if j2 else None, 1.0)):
            if jid == 0:
                continue
            if jid not in cache:
                cache[jid] = pin.getJointJacobian(model, data, jid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
            o = data.oMi[jid].translation
            r0, r1, r2 = float(point[0] - o[0]), float(point[1] - o[1]), float(point[2] - o[2])
            # linear velocity of the witness point: v_o + w x r = J_lin - [r]x J_ang, along the
            # normal: n . J_lin - n . (r x J_ang) = n . J_lin - (n x r) . J_ang (one product
            # with the Jacobian's six rows; numpy's cross costs more than the rest together)
            w = np.array([n0, n1, n2, n2 * r1 - n1 * r2, n0 * r2 - n2 * r0, n1 * r0 - n0 * r1])
            grad += sign * (w @ cache[jid])
        return grad[:self.n]

    def distance_gradient(self, q_left_rad: np.ndarray, k: int) -> np.ndarray:
        """Gradient of pair ``k``'s distance [m/rad] (7,) at ``q_left_rad`` (after
        :meth:`closest_distance` there)."""
        return self._pair_gradient(k, self._witness_jacobians(q_left_rad))

    def closest_pair(self, q_left_rad: np.ndarray) -> tuple[float, np.ndarray, int]:
        """(distance [m], gradient [m/rad] (7,), pair index) of the closest pair."""
        d, k = self.closest_distance(q_left_rad)
        return d, self.distance_gradient(q_left_rad, k), k

    # -------------------------------------------------------------- for the solver
    def speed_map(self) -> tuple[np.ndarray, np.ndarray]:
        """(G, h): the derivative's control points (d/ds, in [rad]) as G z + h, (R n,) with
        R = n_ctrl - 1 (row r n + i: point r of joint i); dq(t) lies in their hull / T."""
        n, F = self.n, self.n_free
        Dm = self.basis.derivative_map
        Df = Dm[:, FIXED_PER_END:self.basis.n_ctrl - FIXED_PER_END]
        bd = self.boundary
        start0, end = boundary_points(self.basis, bd.q0_rad, np.zeros_like(bd.q0_rad), bd.q_goal_rad, 1.0)
        dstart = self.basis.start_map[:, 1:2] * bd.dq0_rad_s[None, :]
        h = (Dm[:, :FIXED_PER_END] @ start0 + Dm[:, -FIXED_PER_END:] @ end).reshape(-1)
        R = Dm.shape[0]
        G = np.zeros((R * n, F * n + 1))
        G[:, :-1] = np.einsum("rk,ij->rikj", Df, np.eye(n)).reshape(R * n, F * n)
        G[:, -1] = (Dm[:, :FIXED_PER_END] @ dstart).reshape(-1)
        return G, h


def ks_max(r: np.ndarray, rho: float) -> tuple[np.ndarray, np.ndarray]:
    """Kreisselmeier-Steinhauser aggregate of ``r`` (M, n) over its first axis: a smooth upper
    bound of the column maxima, exceeding them by at most log(M) / rho; returns (ks (n,),
    weights (M, n): d ks / d r)."""
    top = r.max(axis=0)
    e = np.exp(rho * (r - top))
    total = e.sum(axis=0)
    return top + np.log(total) / rho, e / total
