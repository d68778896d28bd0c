"""Settle and hold through the service's own loop, on plants the controller does not know.

The sag of issue 10 (a payload the controller does not know, a delayed plant) is caught
here: the same reaches with the integral action off leave the hand centimetres off.
"""

import math

import numpy as np
import pytest

from arm import load_arm_model
from policy_runtime.driver import SimulatedSession, run_reach
from policy_runtime.actor import load_actor
from policy_runtime.controllers import MinJerkController, PolicyController, ReachTarget
from policy_runtime.energy import build_power_model
from policy_runtime.loop import ControlLoop, LoopConfig, SimulatedClock
from policy_runtime.settle import IntegralConfig, JointIntegrator, SettleConfig, SettleDetector
from safety.pipeline import FaultLatch, SafetyPipeline
from sim_backend.mujoco_backend import MujocoBackend
from sim_backend.plant import PlantSpec

ARM = load_arm_model()
Q_START = np.array([-0.2, 0.3, 0.0, 0.6, 0.0, 0.0, 0.0])
Q_GOAL = np.array([-0.9, 0.5, 0.2, 1.0, 0.3, 0.2, 0.1])  # hand forward and up: a long lever for the payload
PAYLOAD = PlantSpec(payload_kg=0.5, payload_com_m=(0.05, 0.0, 0.0))
DELAYED = PlantSpec(link_mass_scale=1.1, command_delay_ticks=2)


def _loop(plant: PlantSpec, config: LoopConfig = LoopConfig()) -> tuple[ControlLoop, MujocoBackend]:
    be = MujocoBackend(plant=plant, q0_rad=Q_START)
    loop = ControlLoop(be, ARM, SafetyPipeline.for_arm(ARM), FaultLatch(), build_power_model(ARM), config,
                       SimulatedClock())
    return loop, be


def _target() -> ReachTarget:
    p, R = ARM.fk(Q_GOAL)
    return ReachTarget(p, R, Q_GOAL.copy())


def _true_error_m(be: MujocoBackend, target: ReachTarget) -> float:
    return float(np.linalg.norm(ARM.fk(be.true_state()[0])[0] - target.p_target_m))


def _reach_and_hold(plant: PlantSpec, config: LoopConfig = LoopConfig(), controller: str = "policy",
                    hold_ticks: int = 200):
    loop, be = _loop(plant, config)
    ctl = PolicyController(load_actor(None, ARM)) if controller == "policy" else \
        MinJerkController(float(ARM.dq_max_rad_s[0]), 0.01)
    target = _target()
    session = SimulatedSession(loop)
    out = session.reach(ctl, target)
    p_settled = ARM.fk(be.true_state()[0])[0]
    drift = 0.0
    for _ in session.hold(hold_ticks):
        drift = max(drift, float(np.linalg.norm(ARM.fk(be.true_state()[0])[0] - p_settled)))
    return out, drift, _true_error_m(be, target), loop


@pytest.mark.parametrize("plant", [PAYLOAD, DELAYED], ids=["payload_0.5kg", "delay_2_ticks_mass_1.1"])
def test_reach_settles_and_holds_on_a_foreign_plant(plant):
    out, drift_m, final_err_m, loop = _reach_and_hold(plant)
    assert out.status == "succeeded" and out.reason == "success", out.reason
    assert out.first_entry is not None and out.settled is not None
    assert out.settled["tick"] > out.first_entry["tick"]
    assert out.settled["energy_j"] > out.first_entry["energy_j"] > 0
    assert out.settled["position_error_m"] < 0.005 and out.settled["orientation_error_rad"] < math.radians(1.5)
    assert drift_m < 0.003  # 2 s of the service's hold: the hand stays where it settled
    assert final_err_m < 0.005
    assert np.any(np.abs(loop.integrator.tau_nm) > 0.3)  # the integral carries the unknown load


@pytest.mark.parametrize("plant", [PAYLOAD, DELAYED], ids=["payload_0.5kg", "delay_2_ticks_mass_1.1"])
def test_without_integral_action_the_hand_sags(plant):
    """The regression the test above guards against: the gravity model alone leaves the
    steady-state error of an unknown load (what main shipped)."""
    out, _, final_err_m, _ = _reach_and_hold(plant, LoopConfig(integral=IntegralConfig(gain_nm_per_rad_s=0.0)))
    assert out.first_entry is not None  # the paper's success ...
    assert out.settled is None and out.reason == "not_settled"  # ... but never at the pose
    assert final_err_m > 0.005


def test_paper_mode_stops_at_the_first_entry():
    out, _, _, _ = _reach_and_hold(PlantSpec(), LoopConfig.paper(gravity_feedforward=True), hold_ticks=0)
    assert out.status == "succeeded" and out.settled is None
    assert out.first_entry["tick"] == out.ticks
    assert out.first_entry["energy_j"] == pytest.approx(out.energy_j)
    assert out.first_entry["position_error_m"] < 0.04


def test_minjerk_settles_too():
    out, drift_m, final_err_m, _ = _reach_and_hold(PAYLOAD, controller="minjerk")
    assert out.status == "succeeded" and out.settled is not None
    assert drift_m < 0.003 and final_err_m < 0.005


class _Recorder:
    """Wraps a backend and keeps every written command."""

    def __init__(self, backend):
        self.backend, self.commands = backend, []
        self.name, self.dt_s = backend.name, backend.dt_s

    def read_state(self):
        return self.backend.read_state()

    def write_command(self, command):
        self.commands.append(command)
        self.backend.write_command(command)

    def reset(self, q):
        self.backend.reset(q)

    def close(self):
        self.backend.close()


def test_hold_targets_the_captured_pose_not_the_measured_one():
    be = _Recorder(MujocoBackend(plant=PAYLOAD, q0_rad=Q_START))
    loop = ControlLoop(be, ARM, SafetyPipeline.for_arm(ARM), FaultLatch(), build_power_model(ARM), LoopConfig(),
                       SimulatedClock())
    session = SimulatedSession(loop)
    out = session.reach(PolicyController(load_actor(None, ARM)), _target())
    assert out.settled is not None
    captured = loop.q_hold_rad.copy()
    assert np.abs(captured - Q_GOAL).max() < 0.01  # the reference came to rest at the IK goal
    be.commands.clear()
    held = list(session.hold(50))
    assert len(held) == 50
    for s in held:
        assert not np.allclose(s.q_rad, captured, atol=0, rtol=0)
    for cmd in be.commands:
        np.testing.assert_array_equal(cmd.q_target_rad, captured)
        np.testing.assert_array_equal(cmd.dq_cmd_rad_s, np.zeros(7))


def test_idle_hold_at_start_up_captures_the_first_pose_and_keeps_it_under_a_payload():
    loop, be = _loop(PAYLOAD)
    s0 = be.read_state()
    drift = 0.0
    p0 = ARM.fk(s0.q_rad)[0]
    session = SimulatedSession(loop)  # engages at its first tick: captures the pose it finds
    for _ in range(300):
        session.tick()
        drift = max(drift, float(np.linalg.norm(ARM.fk(be.true_state()[0])[0] - p0)))
    np.testing.assert_array_equal(loop.q_hold_rad, s0.q_rad)
    assert np.linalg.norm(ARM.fk(be.true_state()[0])[0] - p0) < 0.002  # back at the captured pose
    assert drift < 0.03  # the unknown payload pulls it down at first (sagged ~1-2 cm), the integral brings it back


#: The foreign plant (``results/collision/foreign_plant.toml``, without its body geoms) and a
#: pose where it holds on the edge: report-seed target 15 of 50 (seed 2026), its admission IK
#: goal, arm out to the side with the wrist roll at its limit. The payload 10 cm out: where
#: the plant of that measurement carried it (until 2026-12-21 MuJoCo's add_body put the
#: payload's centre at twice ``payload_com_m``), the edge this hold sits on.
FOREIGN = PlantSpec(payload_kg=0.5, payload_com_m=(0.10, 0.0, 0.0), link_mass_scale=1.15, damping_scale=3.0,
                    frictionloss_scale=3.0, torque_scale=0.9, kp_scale=0.8, kd_scale=0.8, command_delay_ticks=2,
                    q_noise_rad=0.001, dq_noise_rad_s=0.05)
Q_EDGE = np.array([-2.5609, 0.9059, -1.6785, 1.8894, 1.972, 0.3153, -0.5635])


def _hold_released_off_pose(config: LoopConfig, ticks: int = 800) -> np.ndarray:
    """The hold of ``Q_EDGE`` on the foreign plant, the arm released at rest 0.1 rad off it
    (shoulder roll, half that at the elbow: a bump, or a reach arriving with overshoot);
    returns the measured joint positions of every hold tick [rad], (ticks, 7)."""
    q0 = Q_EDGE.copy()
    q0[1] -= 0.1
    q0[3] -= 0.05
    be = MujocoBackend(plant=FOREIGN, q0_rad=q0)
    loop = ControlLoop(be, ARM, SafetyPipeline.for_arm(ARM), FaultLatch(), build_power_model(ARM), config,
                       SimulatedClock())
    session = SimulatedSession(loop)
    session.engage()  # one tick holding the pose it found ...
    loop.capture_hold(Q_EDGE)  # ... then the hold of Q_EDGE, as after a reach that arrived off it
    return np.array([session.tick().q_rad.copy() for _ in range(ticks)])


def test_a_hold_released_off_its_pose_on_the_foreign_plant_converges():
    """The integral runs only while the arm is at rest: it cannot wind up against the
    weaker motor's hidden saturation while the arm swings back."""
    q = _hold_released_off_pose(LoopConfig())
    assert np.ptp(q[-200:], axis=0).max() < 0.02  # at rest: sensor noise (0.001 rad) only
    assert np.abs(q[-200:] - Q_EDGE).max() < 0.02


def test_without_the_arm_speed_gate_the_hold_winds_up_into_a_limit_cycle():
    """The regression the test above guards against (what main shipped before issue 15): the
    reference is at rest, the integral winds up while the arm swings, and the hold ends in a
    shoulder oscillation of about +-0.45 rad that never decays."""
    q = _hold_released_off_pose(LoopConfig(integral=IntegralConfig(arm_speed_gate_rad_s=math.inf)))
    assert np.ptp(q[-200:, 1]) > 0.3


def test_safe_stop_captures_the_stop_pose():
    loop, be = _loop(PlantSpec())
    s = be.read_state()
    loop.safe_stop_command(s)
    np.testing.assert_array_equal(loop.q_hold_rad, s.q_rad)


# ------------------------------------------------------------------ units
def test_integrator_is_bounded_gated_and_does_not_wind_up_a_clamped_joint():
    limit = np.array([25.0] * 5 + [5.0] * 2)
    integ = JointIntegrator(IntegralConfig(gain_nm_per_rad_s=100.0, limit_fraction=0.3, gate_speed_rad_s=0.2), limit)
    q, still = np.zeros(7), np.zeros(7)
    err = np.full(7, 0.1)
    integ.update(err, np.zeros(7), q, still, 0.01)
    np.testing.assert_allclose(integ.tau_nm, 0.1)  # 100 * 0.1 * 0.01
    before = integ.tau_nm.copy()
    integ.update(err, np.full(7, 0.5), q, still, 0.01)  # reference moving: frozen
    np.testing.assert_array_equal(integ.tau_nm, before)
    clamped = np.zeros(7, bool)
    clamped[0] = True
    integ.update(err, np.zeros(7), q, still, 0.01, clamped)
    assert integ.tau_nm[0] == before[0] and integ.tau_nm[1] > before[1]
    integ.update(-err, np.zeros(7), q, still, 0.01, clamped)  # unwinding a clamped joint is allowed
    assert integ.tau_nm[0] < before[0]
    for _ in range(10_000):
        integ.update(err, np.zeros(7), q, still, 0.01)
    np.testing.assert_allclose(integ.tau_nm, 0.3 * limit)


def test_integrator_is_frozen_while_the_arm_swings_but_not_by_sensor_noise():
    """Reference at rest (a hold): one joint swinging at 1 rad/s freezes every joint's
    integral once its filtered speed passes the 0.2 rad/s gate; 0.05 rad/s white sensor
    noise (the foreign plant's) does not."""
    limit = np.array([25.0] * 5 + [5.0] * 2)
    integ = JointIntegrator(IntegralConfig(gain_nm_per_rad_s=100.0), limit)
    rng = np.random.default_rng(3)
    err, ref_speed = np.full(7, 0.01), np.zeros(7)
    for _ in range(100):
        integ.update(err, ref_speed, np.zeros(7), rng.normal(0.0, 0.05, 7), 0.01)
    np.testing.assert_allclose(integ.tau_nm, 100 * 100.0 * 0.01 * 0.01)  # 1 N m: never gated by the noise
    swing = np.zeros(7)
    swing[1] = 1.0
    taus = []
    for _ in range(20):
        taus.append(integ.update(err, ref_speed, np.zeros(7), swing, 0.01).copy())
    assert np.abs(integ.dq_filtered_rad_s[1]) > 0.2
    np.testing.assert_array_equal(taus[-1], taus[5])  # frozen after the filter passed the gate
    integ.reset()
    assert not integ.tau_nm.any() and not integ.dq_filtered_rad_s.any()
    with pytest.raises(ValueError):
        IntegralConfig(arm_speed_gate_rad_s=0.0)


def test_settle_detector_tolerates_noise_but_not_motion():
    cfg = SettleConfig()
    rng = np.random.default_rng(0)
    quiet = SettleDetector(cfg, 0.01)
    quiet.reset(np.zeros(7))
    done = [quiet.update(0.001, 0.005, rng.normal(0, 0.05, 7), rng.normal(0, 0.0005, 6), np.zeros(7))
            for _ in range(100)]
    assert any(done)
    moving = SettleDetector(cfg, 0.01)
    moving.reset(np.zeros(7))
    assert not any(moving.update(0.001, 0.005, np.full(7, 0.2), np.zeros(6), np.zeros(7)) for _ in range(100))
    lagging = SettleDetector(cfg, 0.01)  # at the pose but still off the reference: the integral will move it
    lagging.reset(np.zeros(7))
    lag = np.array([0.004, 0, 0, 0, 0, 0])  # 4 mm of joint error seen at the hand
    assert not any(lagging.update(0.001, 0.005, np.zeros(7), lag, np.zeros(7)) for _ in range(100))
    far = SettleDetector(cfg, 0.01)
    far.reset(np.zeros(7))
    assert not any(far.update(0.02, 0.005, np.zeros(7), np.zeros(6), np.zeros(7)) for _ in range(100))
