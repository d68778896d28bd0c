"""Tests of the simulated backends: MuJoCo PD backend and the kinematic perfect tracker."""

from __future__ import annotations

import numpy as np
import pytest

from arm import load_arm_model
from arm.model import N_JOINTS
from hw_interface import Backend
from safety import SafetyPipeline, SafetyTrip, safe_stop_command
from sim_backend.kinematic import KinematicBackend, perfect_tracker_step
from sim_backend.mujoco_backend import MujocoBackend
from sim_backend.mujoco_model import substeps_per_period
from hw_interface import (
    BackendClosedError,
    ControlPeriodError,
    InvalidCommandError,
    JointCommand,
)

N = N_JOINTS


@pytest.fixture(scope="module")
def arm():
    return load_arm_model()


@pytest.fixture()
def mj():
    backend = MujocoBackend()
    yield backend
    backend.close()


_CLEAR = {}


def _random_q(arm, rng, shrink=0.15, clearance_m=0.03):
    """A random configuration at least ``clearance_m`` from the G1's body (the plant has
    its collision geoms: a configuration inside the torso is not where a PD test holds)."""
    from arm.collision import CollisionModel

    cm = _CLEAR.setdefault("model", CollisionModel(arm))
    lo = arm.q_min_rad + shrink * arm.q_range_rad
    hi = arm.q_max_rad - shrink * arm.q_range_rad
    while True:
        q = rng.uniform(lo, hi)
        if cm.clearance(q).distance_m >= clearance_m:
            return q


def _pd(q_t, kp, kd, tau_ff, dq_cmd=None):
    full = lambda v: np.broadcast_to(np.asarray(v, float), (N,)).copy()  # noqa: E731
    return JointCommand(full(q_t), full(0.0 if dq_cmd is None else dq_cmd), full(kp), full(kd), full(tau_ff))


# ------------------------------------------------------------------ set-up
def test_substeps_and_protocol(mj, arm):
    assert mj.timestep_s == 0.002 and mj.dt_s == 0.01 and mj.n_substeps == 5
    assert isinstance(mj, Backend) and mj.name == "mujoco"
    kin = KinematicBackend(arm)
    assert isinstance(kin, Backend) and kin.name == "kinematic" and kin.dt_s == 0.01
    np.testing.assert_array_equal(mj.tau_max_nm, arm.torque_limit_nm)
    np.testing.assert_array_equal(mj.tau_min_nm, -arm.torque_limit_nm)
    np.testing.assert_allclose(mj.q_min_rad, arm.q_min_rad)
    np.testing.assert_allclose(mj.q_max_rad, arm.q_max_rad)


def test_control_period_must_be_integer_multiple():
    assert substeps_per_period(0.01, 0.002) == 5
    for dt in (0.011, 0.001, 0.0, -0.01, float("nan")):
        with pytest.raises(ControlPeriodError) as exc:
            substeps_per_period(dt, 0.002)
        assert exc.value.timestep_s == 0.002
    with pytest.raises(ControlPeriodError):
        MujocoBackend(dt_s=0.005)  # 2.5 substeps


# ------------------------------------------------------------ torque limits
def test_applied_torque_never_exceeds_actuator_limits(arm):
    """50 random commands, many absurd (gains up to 1e5, targets +-10 rad): every
    substep's applied torque stays within the actuator limits and the state stays finite."""
    rng = np.random.default_rng(1)
    fine = MujocoBackend(dt_s=0.002)  # one substep per write: every substep observed
    coarse = MujocoBackend()
    lim = arm.torque_limit_nm + 1e-9
    n_saturated = 0
    for k in range(50):
        q0 = _random_q(arm, rng, shrink=0.0)
        scale = 10.0 ** rng.uniform(0, 5)
        cmd = JointCommand(rng.uniform(-10, 10, N), rng.uniform(-20, 20, N), rng.uniform(0, scale, N),
                           rng.uniform(0, scale / 10, N), rng.uniform(-100, 100, N))
        for backend in (fine, coarse):
            backend.reset(q0)
            for _ in range(5):
                backend.write_command(cmd)
                s = backend.read_state()
                assert np.all(np.abs(backend.last_tau_applied_nm) <= lim), k
                assert np.all(np.abs(s.tau_nm) <= lim), k
                # ctrl and actuator_force are the law before clipping (issue 14); what the
                # joint receives is qfrc_actuator
                assert np.all(np.abs(backend.data.qfrc_actuator) <= lim), k
                assert np.all(np.isfinite(s.q_rad)) and np.all(np.isfinite(s.dq_rad_s))
        n_saturated += int(coarse.last_saturated.any())
        assert 0.0 <= coarse.last_saturation_fraction <= 1.0
    assert n_saturated > 25  # the sample really drives the actuators into their limits
    fine.close()
    coarse.close()


def test_saturation_flags(mj, arm):
    q = arm.q_centre_rad
    mj.reset(q)
    mj.write_command(_pd(q, 50.0, 1.5, arm.gravity_torque(q)))
    assert not mj.last_saturated.any() and mj.last_saturation_fraction == 0.0
    big = q.copy()
    big[5] += 1.0  # 50 N m asked of a 5 N m wrist pitch
    mj.write_command(_pd(big, 50.0, 1.5, arm.gravity_torque(q)))
    np.testing.assert_array_equal(mj.last_saturated, [False] * 5 + [True, False])
    assert mj.last_saturation_fraction == 1.0 and mj.last_tau_applied_nm[5] == pytest.approx(5.0)
    assert mj.saturation_fraction == pytest.approx(0.5)  # 5 of the 10 substeps since reset


def test_mean_torque_is_reported(mj, arm):
    q = arm.q_centre_rad
    mj.reset(q)
    np.testing.assert_array_equal(mj.read_state().tau_nm, np.zeros(N))
    ff = np.array([1.0, -2.0, 0.5, 3.0, -0.5, 0.2, -0.1])
    mj.write_command(_pd(q, 0.0, 0.0, ff))  # pure feed-forward: applied = tau_ff every substep
    np.testing.assert_allclose(mj.read_state().tau_nm, ff, atol=1e-12)
    np.testing.assert_allclose(mj.last_tau_applied_nm, ff, atol=1e-12)


# --------------------------------------------------------------- tracking
def test_holds_configuration_under_moderate_pd(mj, arm):
    rng = np.random.default_rng(2)
    for _ in range(3):
        q_t = _random_q(arm, rng)
        cmd = _pd(q_t, 50.0, 1.5, arm.gravity_torque(q_t))
        mj.reset(q_t + rng.uniform(-0.05, 0.05, N))  # start off target
        for _ in range(100):  # 1 s
            mj.write_command(cmd)
        s = mj.read_state()
        assert np.max(np.abs(s.q_rad - q_t)) < 0.01
        assert np.max(np.abs(s.dq_rad_s)) < 0.05
        assert not mj.last_saturated.any()


def test_pinocchio_fk_matches_mujoco_body_pose(mj, arm):
    rng = np.random.default_rng(3)
    for _ in range(5):
        q = _random_q(arm, rng, shrink=0.0)
        mj.reset(q)
        p_mj, R_mj = mj.body_pose("left_wrist_yaw_link")
        p_pin, R_pin = arm.fk(q)
        np.testing.assert_allclose(p_mj, p_pin, atol=1e-9)
        np.testing.assert_allclose(R_mj, R_pin, atol=1e-9)
    # also after stepping (mj_step leaves poses of the pre-step state in data)
    mj.write_command(_pd(q, 50.0, 1.5, arm.gravity_torque(q), dq_cmd=0.5))
    p_mj, _ = mj.body_pose("left_wrist_yaw_link")
    np.testing.assert_allclose(p_mj, arm.fk(mj.read_state().q_rad)[0], atol=1e-9)


def test_safe_stop_brakes_a_moving_arm(mj, arm):
    q0 = arm.q_centre_rad
    mj.reset(q0)
    drive = _pd(q0 + 0.6, 50.0, 1.5, arm.gravity_torque(q0))
    for _ in range(8):
        mj.write_command(drive)
    s = mj.read_state()
    assert np.max(np.abs(s.dq_rad_s)) > 0.5
    for _ in range(50):
        s = mj.read_state()
        mj.write_command(safe_stop_command(s.q_rad, s.dq_rad_s, tau_ff_nm=arm.gravity_torque(s.q_rad)))
    assert np.max(np.abs(mj.read_state().dq_rad_s)) < 0.05


# -------------------------------------------------------------- validation
def test_invalid_commands_raise_without_stepping(mj, arm):
    q = arm.q_centre_rad
    mj.reset(q)
    before, t_before = mj.read_state(), mj.data.time
    good = _pd(q, 50.0, 1.5, 0.0)
    bad_kp = good.kp_nm_per_rad.copy()
    bad_kp[2] = np.nan
    cases = [
        (JointCommand(good.q_target_rad, good.dq_cmd_rad_s, bad_kp, good.kd_nm_s_per_rad, good.tau_ff_nm),
         "kp_nm_per_rad", "non_finite"),
        (JointCommand(good.q_target_rad[:6], good.dq_cmd_rad_s, good.kp_nm_per_rad, good.kd_nm_s_per_rad,
                      good.tau_ff_nm), "q_target_rad", "shape"),
        (object(), "q_target_rad", "missing"),
    ]
    for cmd, field, problem in cases:
        with pytest.raises(InvalidCommandError) as exc:
            mj.write_command(cmd)
        assert (exc.value.field, exc.value.problem) == (field, problem)
    assert exc.value.index is None
    assert mj.read_state() is before and mj.data.time == t_before
    with pytest.raises(InvalidCommandError):
        mj.reset(arm.q_max_rad + 0.1)
    with pytest.raises(InvalidCommandError):
        mj.reset(np.zeros(6))


def test_close_makes_calls_raise(arm):
    for backend in (MujocoBackend(), KinematicBackend(arm)):
        backend.close()
        backend.close()  # idempotent
        with pytest.raises(BackendClosedError):
            backend.read_state()
        with pytest.raises(BackendClosedError):
            backend.write_command(_pd(np.zeros(N), 1.0, 1.0, 0.0))
        with pytest.raises(BackendClosedError) as exc:
            backend.reset(np.zeros(N))
        assert exc.value.backend == backend.name and exc.value.operation == "reset"


# --------------------------------------------------------------- kinematic
def test_kinematic_backend_reproduces_perfect_tracker(arm):
    rng = np.random.default_rng(4)
    kin = KinematicBackend(arm)
    q0 = _random_q(arm, rng)
    kin.reset(q0)
    s0 = kin.read_state()
    np.testing.assert_allclose(s0.tau_nm, arm.gravity_torque(q0))
    assert s0.stamp_s == 0.0 and np.all(s0.dq_rad_s == 0)
    q, dq = q0.copy(), np.zeros(N)
    for k in range(30):
        dq_cmd = rng.uniform(-20, 20, N)  # large: the joint limits clip some steps
        kin.write_command(_pd(rng.uniform(-1, 1, N), rng.uniform(0, 100), 1.0, 0.0, dq_cmd=dq_cmd))
        q_next, dq_next = perfect_tracker_step(q, dq_cmd, 0.01, arm.q_min_rad, arm.q_max_rad)
        tau = arm.rnea(q, dq, (dq_next - dq) / 0.01)
        s = kin.read_state()
        np.testing.assert_array_equal(s.q_rad, q_next)
        np.testing.assert_array_equal(s.dq_rad_s, dq_next)
        np.testing.assert_allclose(s.tau_nm, tau, rtol=1e-12, atol=1e-12)
        assert s.seq == s0.seq + k + 1 and s.stamp_s == pytest.approx((k + 1) * 0.01)
        assert np.isnan(s.power_w)
        q, dq = q_next, dq_next
    assert np.all(q >= arm.q_min_rad) and np.all(q <= arm.q_max_rad)
    with pytest.raises(InvalidCommandError) as exc:
        kin.reset(arm.q_min_rad - 0.1)
    assert exc.value.problem == "out_of_range" and exc.value.index == 0


# ------------------------------------------------- one pipeline, both backends
@pytest.mark.parametrize("make", [MujocoBackend, KinematicBackend])
def test_same_safety_pipeline_runs_on_each_backend(make, arm):
    """A reach to centre + 0.3 rad, the target ramped at 1 rad/s. (Ramped at the full
    2.5 rad/s, kp 50 / kd 1.5 is under-damped on the shoulder in MuJoCo: it overshoots to
    ~4.8 rad/s.)"""
    backend = make()
    safety = SafetyPipeline.for_arm(arm)
    goal = arm.q_centre_rad + 0.3
    backend.reset(arm.q_centre_rad)
    q_t = arm.q_centre_rad.copy()
    kp, kd = np.full(N, 50.0), np.full(N, 1.5)
    for k in range(100):
        s = backend.read_state()
        dq_cmd = np.clip((goal - q_t) / backend.dt_s, -1.0, 1.0)
        q_t = q_t + dq_cmd * backend.dt_s
        try:
            safety.check_state(k * backend.dt_s, s.q_rad, s.dq_rad_s, s.seq, s.stamp_s, s.tau_nm)
            shaped = safety.shape_command(s.q_rad, s.dq_rad_s, q_t, dq_cmd, kp, kd, arm.gravity_torque(s.q_rad))
        except SafetyTrip as trip:
            pytest.fail(f"unexpected trip at tick {k}: {trip.to_dict()}")
        assert shaped.clamped.shape == (N,) and shaped.clamped.dtype == bool
        backend.write_command(shaped.command)
    assert np.max(np.abs(backend.read_state().q_rad - goal)) < 0.02
    backend.close()


def test_shaped_command_is_not_saturated_in_its_first_substep(arm):
    """Clamp and MuJoCo evaluate the same law: a shaped absurd command applies exactly the
    predicted (clamped) torque in the substep at the state it was shaped for."""
    rng = np.random.default_rng(5)
    fine = MujocoBackend(dt_s=0.002)
    safety = SafetyPipeline.for_arm(arm)
    for _ in range(10):
        fine.reset(_random_q(arm, rng))
        s = fine.read_state()
        kp, kd = rng.uniform(0, 1e4, N), rng.uniform(0, 1e2, N)
        ff = rng.uniform(-1, 1, N) * arm.torque_limit_nm
        shaped = safety.shape_command(s.q_rad, s.dq_rad_s, rng.uniform(-3, 3, N), rng.uniform(-5, 5, N), kp, kd, ff)
        assert shaped.clamped.any()
        fine.write_command(shaped.command)
        c = shaped.command
        predicted = c.kp_nm_per_rad * (c.q_target_rad - s.q_rad) + c.kd_nm_s_per_rad * (c.dq_cmd_rad_s - s.dq_rad_s) + ff
        assert not fine.last_saturated.any()
        np.testing.assert_allclose(fine.last_tau_applied_nm, predicted, atol=1e-6)
    fine.close()


def test_simulated_power_sensor_reports_window_means(arm):
    from policy_runtime.energy import build_power_model
    from sim_backend.mujoco_backend import MujocoBackend
    from sim_backend.power_sensor import SimulatedPowerSensor

    pm = build_power_model(arm)
    be = MujocoBackend()
    be.reset(arm.q_centre_rad)
    be.power_sensor = SimulatedPowerSensor(pm, period_s=0.1, noise_w=0.0)
    readings, truth = [], []
    kp, kd = np.full(7, 50.0), np.full(7, 1.5)
    for k in range(30):
        q_t = arm.q_centre_rad + 0.3 * np.sin(0.2 * k)
        from hw_interface import JointCommand

        be.write_command(JointCommand(q_t, np.zeros(7), kp, kd, np.zeros(7)))
        s = be.read_state()
        truth.append(float(pm.power_w(s.tau_nm[None], s.dq_rad_s[None])[0]))
        readings.append(s.power_w)
    assert np.isnan(readings[0])
    assert readings[9] == pytest.approx(np.mean(truth[:10]), rel=1e-9)  # window (0, 0.1 s]
    assert readings[15] == readings[10] and readings[19] == pytest.approx(np.mean(truth[10:20]), rel=1e-9)


# ------------------------------------------- the driver law in MuJoCo (issue 14)
#: Periods of the equivalence runs [-] (4 s simulated per plant).
EQUIV_PERIODS = 400
#: New random target every this many periods [-].
EQUIV_HOLD_TICKS = 25
#: Equivalence tolerances, new backend vs the Python-PD reference: q [rad], dq [rad/s],
#: tau [N m]. Both integrate the same law at the same substep states; they differ only in
#: float rounding (ctrl = kp q_t + ... - kp q instead of kp (q_t - q), Euler's M + h B
#: factorisation instead of implicitfast's). Measured max over the four plants below,
#: seed 11: q 4.3e-13 rad, dq 6.0e-12 rad/s, tau 1.3e-11 N m; seeds 0..7: 2.0e-12 rad,
#: 1.1e-10 rad/s, 4.2e-10 N m (the torque-scale-1.25 plant, saturating and touching most).
#: The tolerances leave 24..90x over the worst seed for rounding grown by other libraries.
EQUIV_Q_TOL_RAD, EQUIV_DQ_TOL_RAD_S, EQUIV_TAU_TOL_NM = 1e-10, 1e-8, 1e-8


#: Gain ranges of the equivalence commands [N m/rad], [N m s/rad]: up to 4x the paper's
#: kp 50 and 2x its kd 1.5. Beyond kd ~4.5 N m s/rad the explicit 2 ms PD of the wrist
#: (h kd / M > 2, M ~ 0.0045 kg m^2 with armature) is unstable: the arm chatters between
#: the torque limits, the substep dynamics are chaotic and any rounding difference grows
#: ~10x per period (measured: 6e-9 -> 6e-6 rad/s in 3 periods at kd 8..33), so there only
#: bounds can be compared (test_applied_torque_never_exceeds_actuator_limits).
EQUIV_KP, EQUIV_KD = (10.0, 200.0), (0.3, 3.0)


def _equivalence_commands(arm, rng, n):
    """Random commands, half of the holds gentle (targets in the middle half of the ranges,
    soft gains, small feed-forward), half harsh (targets anywhere, inside the body too,
    feed-forward up to the limits): the drivers saturate in part of the substeps and the
    arm touches the body."""
    cmds = []
    for k in range(n):
        if k % EQUIV_HOLD_TICKS == 0:
            harsh = rng.uniform() < 0.5
            shrink = 0.0 if harsh else 0.25
            q_t = rng.uniform(arm.q_min_rad + shrink * arm.q_range_rad, arm.q_max_rad - shrink * arm.q_range_rad)
            kp_hi = EQUIV_KP[1] if harsh else EQUIV_KP[0] + 0.25 * (EQUIV_KP[1] - EQUIV_KP[0])
            kp, kd = rng.uniform(EQUIV_KP[0], kp_hi, N), rng.uniform(*EQUIV_KD, N)
            ff_amp = rng.uniform(0, 1 if harsh else 0.1) * arm.torque_limit_nm
        cmds.append(JointCommand(q_t, rng.normal(0, 0.5, N), kp, kd, rng.uniform(-1, 1, N) * ff_amp))
    return cmds


def _run_pair(arm, plant, seed, resets=2):
    """The same commands on the backend and on the Python-PD reference; returns the max
    |difference| of (true q, true dq, published tau) and asserts everything discrete equal."""
    from tests.mujoco_pd_reference import PythonPDBackend

    rng = np.random.default_rng(seed)
    new, ref = MujocoBackend(plant=plant), PythonPDBackend(plant=plant)
    err = np.zeros(3)
    per_episode = EQUIV_PERIODS // resets
    models, torque_scales = [], set()
    for episode in range(resets):
        q0 = _random_q(arm, rng, shrink=0.05)
        new.reset(q0)
        ref.reset(q0)
        assert new.plant == ref.plant
        if not any(new.model is m for m in models):
            models.append(new.model)
        torque_scales.add(new.plant.torque_scale)
        for cmd in _equivalence_commands(arm, rng, per_episode):
            new.write_command(cmd)
            ref.write_command(cmd)
            (qn, dqn), (qr, dqr) = new.true_state(), ref.true_state()
            sn, sr = new.read_state(), ref.read_state()
            err = np.maximum(err, [np.max(np.abs(qn - qr)), np.max(np.abs(dqn - dqr)),
                                   np.max(np.abs(sn.tau_nm - sr.tau_nm))])
            np.testing.assert_array_equal(new.last_saturated, ref.last_saturated)
            assert new.last_saturation_fraction == ref.last_saturation_fraction
            np.testing.assert_allclose(new.last_tau_applied_nm, ref.last_tau_applied_nm, atol=EQUIV_TAU_TOL_NM)
            np.testing.assert_allclose(sn.q_rad, sr.q_rad, atol=EQUIV_Q_TOL_RAD)  # noise: same draws
            assert sn.seq == sr.seq and sn.stamp_s == sr.stamp_s
        assert new.saturation_fraction == ref.saturation_fraction
        assert new.contacts == ref.contacts
    stats = {"saturation_fraction": new.saturation_fraction, "contact_substeps": new.contacts["substeps"],
             "models": len(models), "torque_scales": len(torque_scales)}
    new.close()
    ref.close()
    return err, stats


_EQUIV_TOML = {
    # a foreign plant with a stronger driver (torque_scale > 1: MuJoCo's own limits clip again)
    "strong": """payload_kg = 0.3
payload_com_m = [0.04, 0.01, 0.0]
link_mass_scale = 1.1
damping_scale = 2.0
frictionloss_scale = 1.5
armature_scale = 1.2
torque_scale = 1.25
kp_scale = 1.3
kd_scale = 0.7
command_delay_ticks = 1
""",
    # randomised: a new plant (payload: the model rebuilt) at every reset
    "randomised": """[randomize]
seed = 3
payload_kg = [0.0, 0.5]
torque_scale = [0.8, 1.2]
kp_scale = [0.8, 1.2]
kd_scale = [0.8, 1.2]
command_delay_ticks = [0, 2]
q_noise_rad = [0.001, 0.001]
dq_noise_rad_s = [0.05, 0.05]
""",
    # randomised drivers only: the model is kept, seek_episode redoes the actuators alone
    "randomised_drivers": """[randomize]
seed = 4
torque_scale = [0.8, 1.2]
kp_scale = [0.8, 1.2]
kd_scale = [0.8, 1.2]
command_delay_ticks = [0, 2]
""",
}


@pytest.mark.parametrize("which", ["nominal", "foreign", "strong", "randomised", "randomised_drivers"])
def test_pd_in_mujoco_matches_the_python_pd_reference(arm, tmp_path, which):
    """The driver law in MuJoCo's actuators reproduces the former Python PD per substep:
    q, dq and the published mean torque within rounding, saturation flags, saturation
    fractions and contact counts equal, on the nominal plant, the repository's foreign
    plant (payload, heavier links, weaker detuned drivers, delay, noise), a stronger one
    and two randomised ones (a new plant per reset, with and without a model rebuild)."""
    from sim_backend.plant import PlantSpec, load_plant

    if which == "nominal":
        plant = PlantSpec()
    elif which == "foreign":
        from pathlib import Path

        plant = load_plant(Path(__file__).resolve().parents[1] / "results" / "collision" / "foreign_plant.toml")
    else:
        f = tmp_path / f"{which}.toml"
        f.write_text(_EQUIV_TOML[which])
        plant = load_plant(f)
    err, stats = _run_pair(arm, plant, seed=11, resets=4 if which.startswith("randomised") else 2)
    assert err[0] <= EQUIV_Q_TOL_RAD and err[1] <= EQUIV_DQ_TOL_RAD_S and err[2] <= EQUIV_TAU_TOL_NM
    assert stats["saturation_fraction"] > 0.05 and stats["contact_substeps"] > 0  # the sample saturates and touches
    if which == "randomised":
        assert stats["models"] == 4 and stats["torque_scales"] == 4  # rebuilt at every reset
    if which == "randomised_drivers":
        assert stats["models"] == 1 and stats["torque_scales"] == 4  # drivers redone on the same model
