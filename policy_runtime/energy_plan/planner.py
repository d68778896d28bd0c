"""The default controller's planner: a minimum-energy reach in tens of milliseconds.

:class:`MinEnergyPlanner` solves :class:`~policy_runtime.energy_plan.problem.MinEnergyProblem`
with a trust-region SQP on the Gauss-Newton curvature (:mod:`.sqp`; the objective's and the
torque and clearance rows' gradients analytic, the speed rows linear) from the measured state
(position and velocity: also from motion, after a preempt) to the IK goal at rest, the
duration free up to the request's cap. It starts from the nearest solved reaches of the
warm-start library (:mod:`.warm_start`) or from the min-jerk-shaped spline at its least-energy
duration, whichever is no worse where it starts; where those end infeasible, from detours
through via-points pushed away from the closest pair, and keeps the best solution that
satisfies every row. No plan: a stated reason (:class:`EnergyPlan.failure`), never an exception.
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass, field

import logging

import numpy as np

from arm import ArmModel
from arm.collision import CollisionModel
from policy_runtime.energy_plan.problem import Boundary, MinEnergyProblem, ks_max
from policy_runtime.energy_plan.sqp import solve_sqp
from policy_runtime.energy_plan.warm_start import WarmStartError, WarmStartLibrary, load_library
from policy_runtime.energy_plan.spline import FIXED_PER_END, SplineBasis, SplineTrajectory
from power import PowerModel
from policy_runtime.energy_plan import DEFAULT_MAX_DURATION_S, SETTLE_ALLOWANCE_S  # noqa: F401 (re-exported)




log = logging.getLogger("g1reach.energy_plan")


class PlanOptionsError(ValueError):
    """An option of :class:`PlanOptions` is out of range. Attributes: field, value, why."""

    def __init__(self, field: str, value, why: str) -> None:
        self.field, self.value, self.why = field, value, why
        super().__init__(f"{field} = {value!r}: {why}")


@dataclass(frozen=True)
class PlanOptions:
    """Attributes:
    n_ctrl: control points per joint [-] (chosen by measurement, ``benchmarks/bench_energy_plan.py``).
    intervals: Simpson intervals of the energy and of the torque and clearance rows [-] (even).
    duration_min_s: shortest plan [s].
    limit_margin: fraction of the speed and torque limits kept free [-] (3 %, as the oracle:
        the 100 Hz tracking of the continuous plan differs by ~1 %).
    joint_margin_rad: kept from each joint limit [rad].
    abs_smoothing_rad_s: eps of the smoothed |dq| [rad/s] (the oracle's 0.02).
    clearance_extra_m: the plan keeps the admission margin plus this [m] at its nodes (the
        100 Hz path between nodes and the tracking lag of the loop come closer: with 5 mm, 1
        of 6 service reaches' rollouts came 0.5 mm inside the margin, measured).
    approach_allowance_m: kept above the runtime guard's margin in its approach rule
        (d + k L grad d . dq >= guard margin + this + ``clearance_extra_m``) [m], for the
        plant's tracking error and its velocity noise, which the guard's prediction multiplies
        by its lookahead L. Chosen: 10 mm, what admission's margin allows the tracking above
        the guard's (``safety.admission.COLLISION_MARGIN_M`` - ``safety.proximity.GUARD_MARGIN_M``).
    approach_lookahead_factor: k, the plan's approach rule looks k times the guard's lookahead
        ahead [-]: a foreign plant closes in faster than the plan by a fraction of its speed
        (gains, payload, delay). Both chosen on issue 10's combined randomised plant with the
        body (``g1reach robustness --controller min_energy --conditions combined --episodes
        200``, every target through admission; 172-173 admitted): with 0 mm, k = 1 (and the
        approach rows only within ``problem.ACTIVATION_M``) 29 reaches stopped for
        ``collision_imminent`` with no contact, on plans at their clearance bound (the hand 43
        mm from the hip closing at 0.42 m/s); 10 mm, k = 1: 9 (the hand at 109 mm closing at
        1.06 m/s where the nominal plan closes at 0.85 m/s); 0 mm, k = 1.5: 7; 10 mm, k = 1.5:
        none, 172 of 172 settled (min-jerk 169).
    max_iter: SQP iterations per start [-] (chosen: 24 by measurement on 200 envelope targets from
        home with the body, ``ReachAdmission`` in-process, 169 admitted, this AMD EPYC VM,
        2026-12-22: the plans' mean energy 12.63 / 12.51 / 12.49 / 12.47 / 12.46 J at 12 / 20 /
        24 / 32 / 40 iterations, objective evaluations per admission p95 16 / 23 / 27 / 35 / 43,
        where the planner before it (12 iterations; no exact mechanical term, no best feasible
        iterate) needed 27 (``scripts/planner_budget.py``); measured on the nominal MuJoCo plant on 26 reaches, the energy to
        settled fell 1.8 % from that planner at 24 iterations; docs/energy.md, *The planner's
        objective taken exactly*).
    trust_radius0: the SQP's first trust radius [rad] (the duration's is ``T_TRUST_SCALE`` x it
        [s]) (chosen: 0.15 by measurement: at 0.5 the first one or two steps of most plans were
        refused; 27 service reaches from home with the body, 12 iterations: plan energy 2.7 %
        above the converged at 0.5, 2.1 % at 0.15, 2.3 % at 0.05; 2026-12-22, this AMD EPYC VM).
    retry_max_iter: SQP iterations of every start after the first [-] (the straight start after
        the library's, the detours around the body: most of them end infeasible, and a reach
        that needs them would otherwise cost its starts times ``max_iter``; chosen: 12, the
        budget before 2026-12-22; measured in docs/energy.md: 60 envelope targets' evaluations p95
        46 -> 33, the plans' mean energy +0.05 %).
    max_starts: starts tried when the first ends infeasible (detours around the body) [-].
    duration_scan: durations tried for the straight start before the SQP, on a geometric
        grid from the shortest its speed rows allow to the cap, the least-energy one kept
        (the objective alone, no clearances: 0.1 ms each) [-] (0: none, the 2x min-jerk
        guess). The SQP's trust region moves T slowly (0.15 s per step at first): started
        at the library's 1.5 s, a short reach from home whose least energy is at 0.45 s
        (holding the arm costs ~5 W) ended at 1.54 s and 5.1 J, above min-jerk's 4.4 J;
        the library's start keeps its own duration and the straight one runs as well when
        the library's plan ends above the scanned start. Chosen: 8 by measurement (mean
        energy over the best of the variants: 50 service reaches with the body's clearance
        1.048 without, 1.021 with; 40 paper targets without clearance 1.041 without, 1.038
        with; scanning the library's start as well: 1.016 and 1.071).
    """

    n_ctrl: int = 16
    intervals: int = 20
    duration_min_s: float = 0.3
    limit_margin: float = 0.03
    joint_margin_rad: float = 1e-3
    abs_smoothing_rad_s: float = 0.02
    clearance_extra_m: float = 0.008
    approach_allowance_m: float = 0.010
    approach_lookahead_factor: float = 1.5
    max_iter: int = 24
    trust_radius0: float = 0.15
    retry_max_iter: int = 12
    max_starts: int = 4
    duration_scan: int = 8

    def __post_init__(self) -> None:
        if self.n_ctrl < 2 * FIXED_PER_END + 1:
            raise PlanOptionsError("n_ctrl", self.n_ctrl, f"needs >= {2 * FIXED_PER_END + 1}")
        if self.intervals < 2 or self.intervals % 2:
            raise PlanOptionsError("intervals", self.intervals, "an even number >= 2")
        if not (math.isfinite(self.duration_min_s) and self.duration_min_s > 0):
            raise PlanOptionsError("duration_min_s", self.duration_min_s, "a positive number of seconds")
        if not (0 <= self.limit_margin < 0.5):
            raise PlanOptionsError("limit_margin", self.limit_margin, "a fraction in [0, 0.5)")
        if self.max_iter < 1 or self.max_starts < 1 or self.retry_max_iter < 1:
            raise PlanOptionsError("max_iter/retry_max_iter/max_starts",
                                   (self.max_iter, self.retry_max_iter, self.max_starts), "need >= 1")
        if not (math.isfinite(self.trust_radius0) and self.trust_radius0 > 0):
            raise PlanOptionsError("trust_radius0", self.trust_radius0, "a positive number of radians")


@dataclass(frozen=True)
class Clearances:
    """What the plan must keep from the body and the scene: the collision model, d_min [m]
    and the runtime guard's margin [m] and lookahead [s] (``safety.proximity``)."""

    collision: CollisionModel
    clearance_m: float
    guard_margin_m: float
    guard_lookahead_s: float

    @classmethod
    def of_admission(cls, collision: CollisionModel, limits=None) -> "Clearances":
        """What admission asks of a path with ``collision`` (the body and the scene): its
        margin and the runtime guard's rule, from ``limits`` (``safety.admission.AdmissionLimits``;
        None: the defaults)."""
        if limits is None:
            from safety.admission import AdmissionLimits

            limits = AdmissionLimits()
        return cls(collision, limits.collision_margin_m, limits.guard_margin_m, limits.guard_lookahead_s)


@dataclass(frozen=True)
class EnergyPlan:
    """A plan, or why there is none.

    Attributes:
        trajectory: the spline (None: see ``failure``).
        energy_j: the plan's absolute arm energy by the power model [J] (nan without a plan).
        duration_s: planned duration [s] (nan without a plan).
        solve_s: wall time of the planning [s]; iterations: SQP iterations, all starts.
        starts: starts tried; status: the SQP's status of the kept start.
        min_clearance_m: the plan's smallest node clearance [m] (inf without a collision model).
        detour: the kept start went around the body (not the straight start).
        failure: why there is no plan (None with one).
        stretch: the factor the plan was slowed by along its path for a foreign plant's room
            in the guard's approach rule (``policy_runtime.energy_plan.room``; 1: as planned) [-].
    """

    trajectory: SplineTrajectory | None
    energy_j: float
    duration_s: float
    solve_s: float
    iterations: int
    starts: int
    status: str
    min_clearance_m: float = math.inf
    detour: bool = False
    failure: str | None = None
    max_duration_s: float = math.nan
    stretch: float = 1.0

    def report(self) -> dict:
        """The admission report's ``plan`` entry (JSON-ready)."""
        def num(v):
            return float(v) if math.isfinite(v) else None

        return {"planner": "min_energy (quintic B-spline, Gauss-Newton SQP)", "energy_j": num(self.energy_j),
                "duration_s": num(self.duration_s), "max_duration_s": num(self.max_duration_s),
                "solve_s": self.solve_s, "iterations": self.iterations, "starts": self.starts,
                "status": self.status, "min_clearance_m": num(self.min_clearance_m), "detour": self.detour,
                "failure": self.failure, "stretch": self.stretch}


GUESS_FACTOR = 2.0
#: The duration's trust radius relative to the control points' [s/rad] (chosen: 0.3 by
#: measurement: the torque responds to T as 1 / T^2, the model's steps in T overshoot).
T_TRUST_SCALE = 0.3
#: Largest row violation a kept plan may have (rows in their own units: fractions of the
#: torque limit, seconds of duration, metres of clearance) (chosen: 1e-3: 1 mm of clearance
#: inside the plan's extra 8 mm, 0.1 % of a torque limit inside its 3 % margin, 1 ms of
#: duration; the admission's 100 Hz rollout check stays the arbiter of the path. At 2e-4 a
#: detour's per-pair approach rows, whose closest pair switches between iterations, ended
#: 0.36 mm short after 12 iterations, measured on tests/test_energy_plan.py's torso path).
FEASIBILITY_TOL = 1e-3
#: Sharpness of the Kreisselmeier-Steinhauser aggregate of the torque rows [-] (chosen:
#: 100; with 2 x 21 entries per joint the aggregate exceeds the largest |tau| / tau_lim by
#: at most log(42) / 100 = 0.037: conservative, on top of the 3 % margin; the speed rows
#: stay linear and exact: aggregated, SciPy's SLSQP crept along them and ran out of iterations).
KS_RHO = 100.0



@functools.lru_cache(maxsize=4)
def _shipped_libraries(n_ctrl: int) -> dict:
    """The shipped warm-start libraries for plans with (True) and without (False) the body's
    clearance rows, None where one does not load (logged); loaded once per process (a planner
    per admission variant shares them; they are read-only)."""
    out = {}
    for with_body in (True, False):
        try:
            out[with_body] = load_library(n_ctrl=n_ctrl, with_body=with_body)
        except WarmStartError as exc:
            log.warning("energy_plan_library_unavailable", extra={"error": str(exc)})
            out[with_body] = None
    return out


def _min_jerk_profile(s: np.ndarray) -> np.ndarray:
    return s ** 3 * (10.0 - 15.0 * s + 6.0 * s * s)


class MinEnergyPlanner:
    """Plans reaches for one arm and power model (thread-unsafe: one per thread or process).

    Args:
        arm, power: the arm model and the identified power model.
        options: :class:`PlanOptions`.
    """

    def __init__(self, arm: ArmModel, power: PowerModel, options: PlanOptions = PlanOptions(),
                 library: "WarmStartLibrary | None | str" = "default") -> None:
        """``library``: amortised warm starts (:mod:`.warm_start`); "default": the shipped ones
        when they match ``options`` (else none, logged), the body's for plans with clearance
        rows and the arm-alone one for plans without; a library: that one for every plan;
        None: none."""
        self.arm, self.power, self.options = arm, power, options
        if library == "default":
            self.libraries = _shipped_libraries(options.n_ctrl)
        else:
            self.libraries = {True: library, False: library}
        o = options
        self.basis = SplineBasis(o.n_ctrl, np.linspace(0.0, 1.0, o.intervals + 1))
        _ = self.basis.B, self.basis.start_map, self.basis.end_map  # built once
        # Greville abscissae of the free control points: where each one "sits" in s
        u, p = self.basis.knots, 5
        grev = np.array([u[i + 1:i + p + 1].mean() for i in range(o.n_ctrl)])
        self._greville_free = grev[FIXED_PER_END:o.n_ctrl - FIXED_PER_END]

    def library_for(self, with_body: bool) -> "WarmStartLibrary | None":
        """The warm starts of plans with (``with_body``) or without the clearance rows."""
        return self.libraries[bool(with_body)]

    def duration_guess_s(self, q0_rad: np.ndarray, q_goal_rad: np.ndarray, max_duration_s: float) -> float:
        """Start duration [s]: 1.5x the min-jerk duration at the speed limit, within [min, cap]
        (measured: the optimum sits at 1.2-2.5x it, closer to the cap the longer the reach)."""
        from policy_runtime.minjerk import plan_min_jerk

        T_mj = float(plan_min_jerk(q0_rad, q_goal_rad, float(self.arm.dq_max_rad_s[0])).duration_s[0])
        return float(np.clip(GUESS_FACTOR * max(T_mj, self.options.duration_min_s), self.options.duration_min_s, max_duration_s))

    def straight_start(self, b: Boundary) -> np.ndarray:
        s = _min_jerk_profile(self._greville_free)[:, None]
        return b.q0_rad[None, :] + s * (b.q_goal_rad - b.q0_rad)[None, :]

    def _detour_starts(self, problem: MinEnergyProblem, b: Boundary, T: float) -> list[np.ndarray]:
        """Starts through a via-point pushed away from the straight start's deepest contact:
        the mid configuration moved along the clearance gradient (and the same with the elbow
        raised more), 0.2 and 0.4 rad."""
        X0 = self.straight_start(b)
        ev = problem.evaluate(problem.pack(X0, T))
        m = int(np.argmin(ev.clear_d))
        _, g, _ = problem.closest_pair(ev.q[m])
        norm = float(np.linalg.norm(g))
        if not math.isfinite(norm) or norm < 1e-9:
            return []
        direction = g / norm
        bump = np.sin(np.pi * self._greville_free)[:, None]
        lo, hi = self.arm.q_min_rad + self.options.joint_margin_rad, self.arm.q_max_rad - self.options.joint_margin_rad
        return [np.clip(X0 + a * bump * direction[None, :], lo, hi) for a in (0.3, 0.6, 1.0)]

    def _scan_duration(self, problem: MinEnergyProblem, X: np.ndarray, GR: np.ndarray, hR: np.ndarray,
                       max_plan_s: float) -> tuple[float, float]:
        """(T [s], energy [J]) of the least-energy duration for the fixed shape ``X`` on a
        geometric grid from the shortest duration its speed rows allow to ``max_plan_s``,
        skipping durations that break a torque limit less its margin; (nan, inf) if none is
        within them."""
        o = self.options
        x = problem.pack(X, 0.0)
        T_min = max(o.duration_min_s, float(np.max(np.abs(GR @ x + hR))))
        if T_min > max_plan_s:
            return math.nan, math.inf
        Ts = np.geomspace(T_min, max_plan_s, max(1, o.duration_scan))
        energy_j, torque_ratio = problem.energy_at_durations(X, Ts)
        energy_j = np.where(torque_ratio <= 1.0 - o.limit_margin, energy_j, np.inf)
        k = int(np.argmin(energy_j))  # the first of equal ones, as the loop this replaced
        return (float(Ts[k]), float(energy_j[k])) if math.isfinite(energy_j[k]) else (math.nan, math.inf)

    def _speed_rows(self, problem: MinEnergyProblem) -> tuple[np.ndarray, np.ndarray]:
        """(GR, hR): the derivative's control points over the speed limit less its margin,
        GR z + hR [s] per joint and point (|GR z + hR| <= T is the speed limit for every t)."""
        v_lim = self.arm.dq_max_rad_s * (1.0 - self.options.limit_margin)
        G, h = problem.speed_map()
        R = G.shape[0] // problem.n
        return G / np.tile(v_lim, R)[:, None], h / np.tile(v_lim, R)

    def straight_estimate(self, q0_rad: np.ndarray, dq0_rad_s: np.ndarray, q_goal_rad: np.ndarray,
                          max_plan_s: float) -> tuple[float, float]:
        """(T [s], energy [J]) of the min-jerk-shaped straight start at its least-energy
        duration within ``max_plan_s`` [s] (the duration scan of :meth:`plan`, no clearance
        rows, no SQP: ~1 ms): a cheap estimate of what a plan to ``q_goal_rad`` costs, for
        comparing goals; (nan, inf) where no duration keeps the limits."""
        b = Boundary(*(np.asarray(v, float) for v in (q0_rad, dq0_rad_s, q_goal_rad)))
        problem = MinEnergyProblem(self.arm, self.power, self.basis, b, self.options.abs_smoothing_rad_s)
        GR, hR = self._speed_rows(problem)
        return self._scan_duration(problem, self.straight_start(b), GR, hR, max_plan_s)

    def plan(self, q0_rad: np.ndarray, dq0_rad_s: np.ndarray, q_goal_rad: np.ndarray,
             max_duration_s: float = DEFAULT_MAX_DURATION_S, clearances: Clearances | None = None) -> EnergyPlan:
        """Plan from the measured q0 [rad], dq0 [rad/s] to ``q_goal_rad`` at rest, settled within
        ``max_duration_s`` [s] (the plan itself lasts at most that less :data:`SETTLE_ALLOWANCE_S`),
        clear of ``clearances`` (None: no collision rows)."""
        return self.plan_within(q0_rad, dq0_rad_s, q_goal_rad, max_duration_s - SETTLE_ALLOWANCE_S, clearances,
                                max_duration_s)

    def plan_within(self, q0_rad: np.ndarray, dq0_rad_s: np.ndarray, q_goal_rad: np.ndarray, max_plan_s: float,
                    clearances: Clearances | None = None, max_duration_s: float = math.nan) -> EnergyPlan:
        """:meth:`plan` with a cap on the plan's own duration ``max_plan_s`` [s] (the oracle's
        comparison: the same cap on the same motion)."""
        t_start = time.perf_counter()
        o, arm = self.options, self.arm
        if not math.isfinite(max_duration_s):
            max_duration_s = max_plan_s + SETTLE_ALLOWANCE_S
        q0, dq0, qg = (np.asarray(v, float) for v in (q0_rad, dq0_rad_s, q_goal_rad))
        if not (math.isfinite(max_plan_s) and max_plan_s >= o.duration_min_s):
            return EnergyPlan(None, math.nan, math.nan, 0.0, 0, 0, "not run",
                              failure=f"max_duration_s {max_duration_s!r} leaves the plan {max_plan_s:.3f} s, below "
                                      f"the shortest plan {o.duration_min_s} s", max_duration_s=max_duration_s)
        b = Boundary(q0, dq0, qg)
        kw = {}
        if clearances is not None:
            kw = dict(collision=clearances.collision, clearance_m=clearances.clearance_m + o.clearance_extra_m,
                      guard_margin_m=clearances.guard_margin_m + o.approach_allowance_m + o.clearance_extra_m,
                      guard_lookahead_s=clearances.guard_lookahead_s * o.approach_lookahead_factor)
        problem = MinEnergyProblem(arm, self.power, self.basis, b, o.abs_smoothing_rad_s, **kw)
        tau_lim = arm.torque_limit_nm * (1.0 - o.limit_margin)
        has_clear = clearances is not None and len(clearances.collision.pair_names) > 0

        # the speed limit for every t, linear in z: v T -+ D >= 0 (D: the derivative's control points)
        GR, hR = self._speed_rows(problem)
        A = np.vstack([-GR, GR])
        A[:, -1] += 1.0
        c_lin = np.concatenate([-hR, hR])

        def limit_terms(z):
            """Per joint: KS of +-tau / tau_lim - 1 over the nodes [-] (<= 0 within the
            limits); the speed rows (T - |D| / v [s], >= 0)."""
            ev = problem.evaluate(z)
            r_t = np.concatenate([ev.tau / tau_lim, -ev.tau / tau_lim]) - 1.0
            ks_t, w_t = ks_max(r_t, KS_RHO)
            M1 = ev.tau.shape[0]
            jt = np.einsum("mi,mik->ik", w_t[:M1] - w_t[M1:], ev.tau_jac / tau_lim[None, :, None])
            return ev, np.concatenate([-ks_t, A @ z + c_lin]), np.vstack([-jt, A])

        def rows(z):
            ev, c, _ = limit_terms(z)
            out = [c]
            if has_clear:
                out += [ev.clear_d - problem.clearance_m, ev.approach - problem.guard_margin_m]
            return np.concatenate(out)

        def rows_jac(z):
            ev, _, J = limit_terms(z)
            out = [J]
            if has_clear:
                out += [ev.clear_jac, ev.approach_jac]
            return np.vstack(out)

        lo = np.tile(arm.q_min_rad + o.joint_margin_rad, problem.n_free)
        hi = np.tile(arm.q_max_rad - o.joint_margin_rad, problem.n_free)
        T0 = self.duration_guess_s(q0, qg, max_plan_s)
        zlo, zhi = np.append(lo, o.duration_min_s), np.append(hi, max_plan_s)
        n_limit_rows = problem.n + A.shape[0]
        soft = np.zeros(n_limit_rows + (2 * len(self.basis.s) if has_clear else 0), dtype=bool)
        soft[n_limit_rows:] = True  # clearance rows: soft in the QP (a start in contact moves out)

        scale = np.ones(problem.size)
        scale[-1] = T_TRUST_SCALE

        def objective(z):
            ev = problem.evaluate(z)
            return ev.energy_j, ev.grad, ev.hessian

        def both_rows(z):
            return rows(z), rows_jac(z)

        straight = self.straight_start(b)
        starts = [(straight, T0, False)]
        library = self.library_for(has_clear)
        if library is not None:  # the nearest solved reaches' shape and duration first
            dX, T_lib, _ = library.guess(q0, qg)
            X_lib = np.clip(straight + dX, lo.reshape(-1, problem.n), hi.reshape(-1, problem.n))
            starts.insert(0, (X_lib, float(np.clip(T_lib, o.duration_min_s, max_plan_s)), False))
        T_detour = T0  # around the body: the unhurried guess (the approach rule binds harder the faster)
        if o.duration_scan > 0:  # the straight start at its least-energy duration (the library's keeps its own)
            T_scan, E_scan = self._scan_duration(problem, straight, GR, hR, max_plan_s)
            if math.isfinite(E_scan):
                T0 = T_scan
                starts[-1] = (straight, T0, False)
        z_straight = np.clip(problem.pack(straight, T0), zlo, zhi)
        straight_j = problem.evaluate(z_straight).energy_j
        library_first = library is not None
        if library_first and has_clear:
            # with the clearance rows, the straight start first where it is at least as good
            # where it starts: no more energy and no larger violation (measured, 200 service
            # reaches from home with the body: p95 of admission 0.22 -> 0.21 s, the plans' mean
            # energy 0.3 % lower; most are short reaches whose scanned duration beats the
            # library's). Not without them: there the library's converged shapes end lower from
            # their longer durations (200 paper targets, cap 3.6 s: 17.27 J with the rule,
            # 17.15 J without; results/oracle/settled_cap3.6_seed2026_n200_v2.json)
            v_straight = float(max(0.0, -np.min(rows(z_straight))))
            z_lib = np.clip(problem.pack(*starts[0][:2]), zlo, zhi)
            v_lib = float(max(0.0, -np.min(rows(z_lib))))
            if straight_j <= problem.evaluate(z_lib).energy_j and v_straight <= v_lib + FEASIBILITY_TOL:
                starts.reverse()
                library_first = False
        best, iterations, tried, best_violation, best_status = None, 0, 0, math.inf, "not run"
        went_around = False
        k = 0
        while k < len(starts) and tried < o.max_starts:
            X0, T_start, detour = starts[k]
            k += 1
            z0 = np.clip(problem.pack(X0, T_start), zlo, zhi)
            res = solve_sqp(objective, both_rows, z0, zlo, zhi, soft, max_iter=o.max_iter if tried == 0 else
                            o.retry_max_iter, scale=scale, delta0=o.trust_radius0)
            tried += 1
            iterations += int(res.iterations)
            z = np.asarray(res.z, float)
            violation = float(max(0.0, -np.min(rows(z))))
            ev = problem.evaluate(z)
            feasible = violation <= FEASIBILITY_TOL and np.all(np.isfinite(z))
            if feasible and (best is None or ev.energy_j < best[1].energy_j):
                best, best_status, best_violation = (z, ev, detour), res.status, 0.0
            elif best is None and violation < best_violation:
                best_violation, best_status = violation, res.status
            if feasible and not (k == 1 and library_first and ev.energy_j > straight_j):
                break  # within the admission budget: the first feasible plan is kept ...
            # ... unless the library's start led somewhere worse than the straight start itself
            # (another basin: 2 of 40 held-out reaches, 2.3x and 4.3x the converged energy)
            if best is None and has_clear and k == len(starts) and not went_around:  # in contact: go around
                went_around = True
                starts += [(X, T_detour, True) for X in self._detour_starts(problem, b, T_detour)]
        solve_s = time.perf_counter() - t_start
        if best is None:
            return EnergyPlan(None, math.nan, math.nan, solve_s, iterations, tried, best_status,
                              failure=f"no plan satisfies every limit and clearance after {tried} starts "
                                      f"(smallest violation {best_violation:.4g}; {best_status})",
                              max_duration_s=max_duration_s)
        z, ev, detour = best
        P, _ = problem.control_points(z)
        traj = SplineTrajectory(P, float(z[-1]))
        return EnergyPlan(traj, ev.energy_j, float(z[-1]), solve_s, iterations, tried, best_status,
                          float(np.min(ev.clear_d)), detour, None, max_duration_s)
