"""The minimum-energy reach as a free-duration optimal-control problem, solved by IPOPT.

Per target: from the episode's initial state at rest, q(0) = q0, dq(0) = 0, to either

- ``REGION``: the paper's success region at the end (eq:r_success: ||e_p|| < d_p and
  ||e_o|| < d_o), the end velocity free (the episode ends there), or
- ``SETTLED``: the settled IK goal at rest, q(T) = q_ik, dq(T) = 0,

minimising the energy of a chosen metric (:mod:`power.metrics`): the absolute arm energy
(eq:power's five terms, no eq:delta_tau baseline subtraction) or the battery energy (plus a
standby power x T), under the joint limits, the speed limit (tab:joint_limits: 2.5 rad/s)
and the torque limits (+-25 N m, +-5 N m on the two last wrist joints), the duration T free.

Transcription (direct multiple shooting of a double integrator): N intervals of one length
h = T / N, piecewise-constant joint acceleration u_i, exact integration
q_{i+1} = q_i + h dq_i + h^2 u_i / 2, dq_{i+1} = dq_i + h u_i; the torque is the rigid-body
RNEA (:mod:`policy_runtime.oracle.dynamics`) at the start, middle and end of every interval, the
energy the Simpson rule of the power over each interval. The solver sees |x| smoothed as
sqrt(x^2 + eps^2); the exact metric is what the campaign reports, from the trajectory
replayed through the kinematic environment at 100 Hz (:mod:`training.oracle.campaign`).
Limits keep a margin (``limit_margin``) so that the 100 Hz replay of the continuous
trajectory stays within the true ones.
"""

from __future__ import annotations

import enum
import hashlib
import inspect
import math
import os
import subprocess
import tempfile
import time
from pathlib import Path
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from arm import ArmModel
from policy_runtime.mdp import PAPER_MDP, MDPConstants
from policy_runtime.trajectory import PiecewiseQuadratic
from power import PowerModel
from policy_runtime.oracle import dynamics as dynamics_module
from policy_runtime.oracle.dynamics import symbolic_arm

#: IPOPT return statuses that count as solved.
SOLVED_STATUSES = ("Solve_Succeeded", "Solved_To_Acceptable_Level")


class EndCondition(str, enum.Enum):
    """Where the oracle's reach ends."""

    REGION = "region"
    SETTLED = "settled"


class OracleOptionsError(ValueError):
    """An option of :class:`OracleOptions` is out of range. Attributes: field, value, why."""

    def __init__(self, field: str, value, why: str) -> None:
        self.field, self.value, self.why = field, value, why
        super().__init__(f"{field} = {value!r}: {why}")


@dataclass(frozen=True)
class OracleOptions:
    """Attributes:
    intervals: N, shooting intervals [-] (chosen: 20, about 0.1 s each; the solver's
        objective and the 100 Hz replay's exact energy then agree within ~1 %, the campaign
        reports both per target).
    metric: "absolute" or "battery" (:mod:`power.metrics`).
    standby_w: rest-of-robot power for the battery metric [W].
    duration_min_s, duration_max_s: bounds of T [s] (max: the 300-step horizon less one
        step, so the 100 Hz replay fits the episode).
    limit_margin: fraction of the speed and torque limits kept free [-] (chosen: 3 %: the
        100 Hz replay's finite-difference torques differ from the continuous ones by up to
        ~1 %, measured).
    joint_margin_rad: kept from each joint limit [rad].
    region_margin: fraction of d_p and d_o the end must be within [-] (the replay checks the
        exact region; 0.9 leaves the 100 Hz sampling room).
    abs_smoothing_rad_s: eps of the smoothed |dq| [rad/s].
    max_iter: IPOPT iteration cap [-].
    hessian: IPOPT's ``hessian_approximation``: "exact" or "limited-memory".
    max_wall_time_s: IPOPT's wall-time cap per solve [s] (None: only ``max_iter``), e.g.
        the admission budget of the ``optimal`` controller.
    compile_dir: where the solver's functions are compiled and cached (None: CasADi's
        virtual machine, no compiler needed, ~3x slower solves).
    mdp: the paper's MDP constants (dt, horizon, success radii, speed limit).
    """

    intervals: int = 20
    metric: str = "absolute"
    standby_w: float = 0.0
    duration_min_s: float = 0.1
    duration_max_s: float = PAPER_MDP.horizon_steps * PAPER_MDP.dt_s - PAPER_MDP.dt_s
    limit_margin: float = 0.03
    joint_margin_rad: float = 1e-3
    region_margin: float = 0.9
    abs_smoothing_rad_s: float = 0.02
    max_iter: int = 400
    hessian: str = "exact"
    max_wall_time_s: float | None = None
    compile_dir: str | None = None
    mdp: MDPConstants = field(default=PAPER_MDP)

    def __post_init__(self) -> None:
        if self.intervals < 2:
            raise OracleOptionsError("intervals", self.intervals, "needs >= 2")
        if self.metric not in ("absolute", "battery"):
            raise OracleOptionsError("metric", self.metric, "choose absolute or battery (net has no minimum)")
        if not (math.isfinite(self.standby_w) and self.standby_w >= 0):
            raise OracleOptionsError("standby_w", self.standby_w, "a power drawn: finite, >= 0 W")
        if self.metric == "absolute" and self.standby_w != 0.0:
            raise OracleOptionsError("standby_w", self.standby_w, "only the battery metric uses a standby power")
        if not (0 < self.duration_min_s < self.duration_max_s):
            raise OracleOptionsError("duration_min_s", (self.duration_min_s, self.duration_max_s), "need 0 < min < max")
        if not (0 <= self.limit_margin < 0.5):
            raise OracleOptionsError("limit_margin", self.limit_margin, "a fraction in [0, 0.5)")
        if not (0 < self.region_margin <= 1):
            raise OracleOptionsError("region_margin", self.region_margin, "a fraction in (0, 1]")
        if self.max_iter < 1:
            raise OracleOptionsError("max_iter", self.max_iter, "needs >= 1")
        if self.max_wall_time_s is not None and not (math.isfinite(self.max_wall_time_s) and self.max_wall_time_s > 0):
            raise OracleOptionsError("max_wall_time_s", self.max_wall_time_s, "a positive number of seconds or None")


#: The oracle's trajectory: what the ``optimal`` controller samples on the control thread.
Trajectory = PiecewiseQuadratic


def trajectory_from_samples(q_of_t, dq_of_t, duration_s: float, intervals: int) -> Trajectory:
    """A :class:`Trajectory` through a planned motion (e.g. min-jerk) for a warm start:
    nodes at q(t_i), dq(t_i); accelerations the velocity differences over h."""
    h = duration_s / intervals
    t = np.arange(intervals + 1) * h
    q, dq = np.asarray(q_of_t(t)), np.asarray(dq_of_t(t))
    return Trajectory(q, dq, np.diff(dq, axis=0) / h, h)


#: Shortest warm-start duration [s] (a min-jerk between nearly equal poses has T -> 0).
MIN_GUESS_DURATION_S = 0.3
#: Where ``g1reach oracle`` and the ``optimal`` controller's evaluation keep the compiled
#: solver functions (one library per model, power parameters, intervals and end condition).
DEFAULT_COMPILE_DIR = "~/.cache/g1reach/oracle"


def min_jerk_guess(q0_rad: np.ndarray, q1_rad: np.ndarray, intervals: int, dq_max_rad_s: float) -> Trajectory:
    """The warm start: min-jerk from q0 to q1 at rest (app:minjerk: peak speed dq_max),
    stretched to at least :data:`MIN_GUESS_DURATION_S`, on ``intervals`` intervals."""
    from policy_runtime.minjerk import plan_min_jerk

    plan = plan_min_jerk(q0_rad, q1_rad, dq_max_rad_s)
    T0 = float(plan.duration_s[0])
    T = max(T0, MIN_GUESS_DURATION_S)
    scaled = plan_min_jerk(q0_rad, q1_rad, dq_max_rad_s * T0 / T) if T0 > 0 else plan
    return trajectory_from_samples(lambda t: np.stack([scaled.position(x)[0] for x in t]),
                                   lambda t: np.stack([scaled.velocity(x)[0] for x in t]), T, intervals)


@dataclass(frozen=True)
class OracleSolution:
    """One solve. Attributes: trajectory (None when IPOPT produced no finite iterate),
    status (IPOPT's return status), solved (status in :data:`SOLVED_STATUSES`), iterations,
    solve_s (wall time [s]), objective_j (the smoothed metric [J])."""

    trajectory: Trajectory | None
    status: str
    solved: bool
    iterations: int
    solve_s: float
    objective_j: float


def _compiled(solver: ca.Function, name: str, directory: str, key: str) -> str:
    """Path of the solver's functions compiled to a shared library, built once per key
    (C from CasADi's code generation, ``cc -O1``: the exact Hessian evaluated ~5x faster
    than CasADi's virtual machine, measured: 11 vs 60 ms per call at 20 intervals; the
    compile takes ~3 min on this 2-core VM, hence the cache)."""
    out = Path(directory).expanduser() / f"{name}_{key}.so"
    if out.exists():
        return str(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=out.parent) as tmp:
        c_file = f"{name}.c"
        cwd = os.getcwd()
        try:
            os.chdir(tmp)
            solver.generate_dependencies(c_file)
        finally:
            os.chdir(cwd)
        so_tmp = Path(tmp) / f"{name}.so"
        cc = os.environ.get("CC", "cc")
        r = subprocess.run([cc, "-O1", "-fPIC", "-shared", str(Path(tmp) / c_file), "-o", str(so_tmp), "-lm"],
                           capture_output=True, text=True)
        if r.returncode != 0:
            raise OracleBuildError(cc, r.returncode, r.stderr[-2000:])
        os.replace(so_tmp, out)  # atomic: a concurrent builder sees the old state or the whole library
    return str(out)


class OracleBuildError(RuntimeError):
    """Compiling the solver's functions failed. Attributes: compiler, returncode, stderr."""

    def __init__(self, compiler: str, returncode: int, stderr: str) -> None:
        self.compiler, self.returncode, self.stderr = compiler, returncode, stderr
        super().__init__(f"{compiler} exited {returncode}: {stderr}")


class OracleProblem:
    """The NLP for one end condition, built once and solved per target.

    Args:
        arm: the arm model (dynamics, limits, end-effector frame).
        power: the power model (eq:power's parameters).
        end: :class:`EndCondition`.
        options: :class:`OracleOptions`.
    """

    def __init__(self, arm: ArmModel, power: PowerModel, end: EndCondition, options: OracleOptions = OracleOptions()) -> None:
        self.arm, self.power, self.end, self.options = arm, power, EndCondition(end), options
        o, n, N = options, arm.model.nv, options.intervals
        self.n = n
        sym = symbolic_arm(arm)
        p = power.params
        eps = o.abs_smoothing_rad_s

        def power_abs(tau, dq):
            adq = ca.sqrt(dq * dq + eps * eps)
            per = ca.DM(p.a) * tau * dq + ca.DM(p.b) * tau * tau + ca.DM(p.c) * adq + ca.DM(p.d) * dq * dq
            pair = ca.dot(adq, ca.DM(p.e) @ adq)  # e strictly upper triangular: sum_{i<j}
            return ca.sum1(per) + pair + o.standby_w

        qs, dqs, us, hs = ca.SX.sym("q", n), ca.SX.sym("dq", n), ca.SX.sym("u", n), ca.SX.sym("h")
        q_m, dq_m = qs + 0.5 * hs * dqs + 0.125 * hs * hs * us, dqs + 0.5 * hs * us
        q_e, dq_e = qs + hs * dqs + 0.5 * hs * hs * us, dqs + hs * us
        tau_s, tau_m, tau_e = sym.rnea(qs, dqs, us), sym.rnea(q_m, dq_m, us), sym.rnea(q_e, dq_e, us)
        energy = hs / 6.0 * (power_abs(tau_s, dqs) + 4.0 * power_abs(tau_m, dq_m) + power_abs(tau_e, dq_e))
        interval = ca.Function("interval", [qs, dqs, us, hs], [energy, q_e, dq_e, ca.vertcat(tau_s, tau_m, tau_e)])
        mapped = interval.map(N)

        # MX around the mapped SX interval: derivatives stay per interval (one SX graph of
        # the whole problem's Hessian was 157 MB of generated C and 90 ms per iteration)
        Q, DQ, U, T = ca.MX.sym("Q", n, N + 1), ca.MX.sym("DQ", n, N + 1), ca.MX.sym("U", n, N), ca.MX.sym("T")
        E, Q_end, DQ_end, TAU = mapped(Q[:, :N], DQ[:, :N], U, ca.repmat(T / N, 1, N))
        g = [ca.vec(Q[:, 1:] - Q_end), ca.vec(DQ[:, 1:] - DQ_end), ca.vec(TAU)]
        tau_lim = np.tile(arm.torque_limit_nm * (1.0 - o.limit_margin), 3 * N)
        lbg = [np.zeros(2 * n * N), -tau_lim]
        ubg = [np.zeros(2 * n * N), tau_lim]
        P = ca.MX.sym("P", 12)  # REGION: p_target [m] (3), R_target (9, column-major)
        if self.end is EndCondition.REGION:
            p_end, R_end = sym.fk(Q[:, N])
            d_p, d_o = o.region_margin * o.mdp.success_position_m, o.region_margin * o.mdp.success_orientation_rad
            e_p = p_end - P[:3]
            R_t = ca.reshape(P[3:], 3, 3)
            g += [ca.sumsqr(e_p), ca.sum1(ca.sum2(R_t * R_end))]  # trace(R_t^T R) = 1 + 2 cos(angle)
            lbg += [np.array([-np.inf]), np.array([1.0 + 2.0 * math.cos(d_o)])]
            ubg += [np.array([d_p * d_p]), np.array([np.inf])]
        x = ca.vertcat(ca.vec(Q), ca.vec(DQ), ca.vec(U), T)
        nlp = {"x": x, "f": ca.sum2(E), "g": ca.vertcat(*g), "p": P}
        ipopt = {"print_level": 0, "max_iter": o.max_iter, "tol": 1e-6, "acceptable_tol": 1e-4,
                 "acceptable_iter": 10, "mu_strategy": "adaptive", "sb": "yes",
                 "hessian_approximation": o.hessian}
        if o.max_wall_time_s is not None:
            ipopt["max_wall_time"] = float(o.max_wall_time_s)
        opts = {"ipopt": ipopt, "print_time": False}
        name = f"oracle_{self.end.value}"
        self._solver = ca.nlpsol(name, "ipopt", nlp, opts)
        if o.compile_dir is not None:
            self._solver = ca.nlpsol(name, "ipopt", _compiled(self._solver, name, o.compile_dir, self._key()), opts)
        self._lbg, self._ubg = np.concatenate(lbg), np.concatenate(ubg)
        self._N = N

    def _key(self) -> str:
        """What the compiled problem depends on: the model, the power parameters, the
        options, CasADi's version and the source that builds the graph (this constructor
        and the dynamics module)."""
        h = hashlib.sha256()
        h.update(self.arm.source_sha256.encode())
        p = self.power.params
        for v in (p.a, p.b, p.c, p.d, p.e):
            h.update(np.asarray(v, float).tobytes())
        o = self.options  # only what enters the graph: bounds and IPOPT's options are inputs
        h.update(repr((o.intervals, o.standby_w, o.abs_smoothing_rad_s, self.end.value)).encode())
        h.update(ca.__version__.encode())
        h.update(inspect.getsource(OracleProblem.__init__).encode())
        h.update(Path(dynamics_module.__file__).read_bytes())
        return h.hexdigest()[:16]

    def _bounds(self, q0_rad: np.ndarray, q_end_rad: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        o, n, N, arm = self.options, self.n, self._N, self.arm
        q_lo = np.tile((arm.q_min_rad + o.joint_margin_rad)[:, None], (1, N + 1))
        q_hi = np.tile((arm.q_max_rad - o.joint_margin_rad)[:, None], (1, N + 1))
        v = arm.dq_max_rad_s * (1.0 - o.limit_margin)
        dq_lo, dq_hi = np.tile(-v[:, None], (1, N + 1)), np.tile(v[:, None], (1, N + 1))
        q_lo[:, 0] = q_hi[:, 0] = q0_rad
        dq_lo[:, 0] = dq_hi[:, 0] = 0.0
        if self.end is EndCondition.SETTLED:
            q_lo[:, N] = q_hi[:, N] = q_end_rad
            dq_lo[:, N] = dq_hi[:, N] = 0.0
        u = np.full(n * N, np.inf)
        lo = np.concatenate([q_lo.ravel("F"), dq_lo.ravel("F"), -u, [o.duration_min_s]])
        hi = np.concatenate([q_hi.ravel("F"), dq_hi.ravel("F"), u, [o.duration_max_s]])
        return lo, hi

    def solve(self, q0_rad: np.ndarray, guess: Trajectory, *, q_end_rad: np.ndarray | None = None,
              p_target_m: np.ndarray | None = None, R_target: np.ndarray | None = None) -> OracleSolution:
        """Solve from ``q0_rad`` [rad] at rest, warm-started at ``guess`` (N intervals):
        SETTLED needs ``q_end_rad`` [rad]; REGION ``p_target_m`` [m] and ``R_target``."""
        N, n = self._N, self.n
        if guess.ddq_rad_s2.shape != (N, n):
            raise ValueError(f"guess has {guess.ddq_rad_s2.shape[0]} intervals, the problem {N}")
        if self.end is EndCondition.SETTLED:
            if q_end_rad is None:
                raise ValueError("SETTLED needs q_end_rad")
            P = np.zeros(12)
        else:
            if p_target_m is None or R_target is None:
                raise ValueError("REGION needs p_target_m and R_target")
            P = np.concatenate([np.asarray(p_target_m, float), np.asarray(R_target, float).ravel("F")])
        lbx, ubx = self._bounds(np.asarray(q0_rad, float), None if q_end_rad is None else np.asarray(q_end_rad, float))
        x0 = np.concatenate([guess.q_rad.T.ravel("F"), guess.dq_rad_s.T.ravel("F"), guess.ddq_rad_s2.T.ravel("F"),
                             [guess.duration_s]])
        x0 = np.clip(x0, lbx, ubx)
        t0 = time.perf_counter()
        out = self._solver(x0=x0, lbx=lbx, ubx=ubx, lbg=self._lbg, ubg=self._ubg, p=P)
        solve_s = time.perf_counter() - t0
        st = self._solver.stats()
        x = np.asarray(out["x"]).ravel()
        traj = None
        if np.all(np.isfinite(x)):
            k = n * (N + 1)
            traj = Trajectory(x[:k].reshape(N + 1, n), x[k:2 * k].reshape(N + 1, n),
                              x[2 * k:2 * k + n * N].reshape(N, n), float(x[-1]) / N)
        status = str(st.get("return_status", "unknown"))
        return OracleSolution(traj, status, status in SOLVED_STATUSES, int(st.get("iter_count", -1)), solve_s,
                              float(out["f"]))
