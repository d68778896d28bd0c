"""The controller manager: one thread, a ticked state machine, guards in every state."""

import threading
import time

import numpy as np
import pytest

from arm.ik import solve_ik
from hw_interface import BackendError, JointState
from policy_runtime.controllers import MinJerkController, ReachTarget
from policy_runtime.energy import build_power_model
from policy_runtime.loop import ControlLoop, LoopConfig, SimulatedClock
from policy_runtime.manager import ArmState, ControllerManager, Reach
from robot_link.weight_file import SavedWeight, WeightFile, same_boot
from safety.clamp import SAFE_STOP_KP_NM_PER_RAD
from safety.pipeline import FaultLatch, SafetyPipeline
from sim_backend.kinematic import KinematicBackend

DT = 0.01


class Blend:
    """A kinematic arm behind an arm_sdk-like blend weight; the state can be corrupted
    (``corrupt``: JointState -> JointState) and the link silenced (``age_s``)."""

    has_blend = True

    def __init__(self, weight: float = 0.0) -> None:
        self.inner = KinematicBackend()
        self.name, self.dt_s = "blend", self.inner.dt_s
        self.arm_sdk_weight = weight
        self.sent: list[tuple[float, object]] = []  # (weight, command) of every write
        self.corrupt = None
        self.age_s = 0.0
        self.reads = 0

    def read_state(self):
        """A new sample at every read, like a robot that streams its state whether commanded or not."""
        s = self.inner.read_state()
        self.reads += 1
        s = JointState(s.q_rad, s.dq_rad_s, s.tau_nm, s.stamp_s, self.reads)
        return self.corrupt(s) if self.corrupt is not None else s

    def write_command(self, cmd) -> None:
        if self.arm_sdk_weight < 1.0:
            raise BackendError(f"weight {self.arm_sdk_weight}: not engaged")
        self.sent.append((1.0, cmd))
        self.inner.write_command(cmd)

    def write_blend(self, cmd, weight: float) -> None:
        self.arm_sdk_weight = float(weight)
        self.sent.append((float(weight), cmd))
        self.inner.write_command(cmd)

    def state_age_s(self) -> float:
        return self.age_s

    def wait_for_state(self, timeout_s: float):
        return self.read_state()

    def reset(self, q) -> None:
        self.inner.reset(q)

    def close(self) -> None:
        self.inner.close()


def _manager(arm, backend, reaches=None, engage=True, **kw):
    loop = ControlLoop(backend, arm, SafetyPipeline.for_arm(arm), FaultLatch(), build_power_model(arm),
                       LoopConfig(), SimulatedClock())
    queue = list(reaches or [])
    ended = []
    m = ControllerManager(loop, lambda: queue.pop(0) if queue else None,
                          on_reach_end=lambda r, run: ended.append((r, run.outcome())), engage=engage, **kw)
    m.queue, m.ended = queue, ended
    return m


def _ticks(m, n: int) -> None:
    for _ in range(n):
        m.tick(m.loop.clock.now() + DT if m.run_ is None else m.run_.deadline_s)


def _reach(arm, q0, offset, cfg=LoopConfig()) -> Reach:
    p, R = arm.fk(q0 + offset)
    sol = solve_ik(arm, p, R, q_init_rad=q0)
    return Reach("t", MinJerkController(2.5, DT), ReachTarget(p, R, sol.q_rad), cfg, threading.Event())


def _speeding(s: JointState) -> JointState:
    return JointState(s.q_rad, s.dq_rad_s + 50.0, s.tau_nm, s.stamp_s, s.seq)


def test_engage_is_a_ramp_of_ticks_one_command_each_then_holding(arm):
    be = Blend()
    be.inner.reset(arm.q_centre_rad)
    m = _manager(arm, be)
    _ticks(m, 1)
    assert m.state is ArmState.ENGAGING and len(be.sent) == 1 and be.sent[0][0] == pytest.approx(0.01)
    _ticks(m, 99)
    weights = [w for w, _ in be.sent]
    assert len(weights) == 100 and np.allclose(np.diff(weights), 0.01) and weights[-1] == 1.0
    assert m.state is ArmState.HOLDING
    q_target = np.array([c.q_target_rad for _, c in be.sent])
    np.testing.assert_allclose(q_target, np.broadcast_to(arm.q_centre_rad, q_target.shape), atol=1e-12)
    _ticks(m, 5)
    assert len(be.sent) == 105 and all(w == 1.0 for w, _ in be.sent[100:])  # one hold per tick


@pytest.mark.parametrize("state", ["released", "engaging", "holding", "reaching", "stopping"])
def test_every_guard_runs_in_every_state(arm, state):
    """A joint moving at 50 rad/s trips the velocity guard whatever the manager is doing."""
    be = Blend(weight=1.0 if state != "engaging" else 0.0)
    q0 = arm.q_centre_rad
    be.inner.reset(q0)
    reach = _reach(arm, q0, np.array([0.4, 0.2, 0.0, 0.3, 0.0, 0.0, 0.0]))
    m = _manager(arm, be, engage=state != "released")
    if state == "released":
        m.engage_wanted = False
    if state == "engaging":
        _ticks(m, 10)
    elif state in ("holding", "reaching", "stopping"):
        _ticks(m, 1)
        assert m.state is ArmState.HOLDING
        if state != "holding":
            m.queue.append(reach)
            _ticks(m, 5)
            if state == "stopping":
                reach.cancel.set()
                be.corrupt = lambda s: JointState(s.q_rad, s.dq_rad_s + 0.5, s.tau_nm, s.stamp_s, s.seq)  # still moving
                _ticks(m, 2)
                be.corrupt = None
    assert m.state.value == state and not m.latch.active
    be.corrupt = _speeding
    _ticks(m, 1)
    assert m.latch.active and m.latch.reason == "joint_velocity"
    assert m.state is (ArmState.RELEASED if state == "released" else ArmState.FAULTED)
    if state == "reaching":
        assert m.ended and m.ended[0][1].reason == "joint_velocity"


def test_cancel_brakes_and_holds_without_a_fault_and_the_next_reach_runs(arm):
    be = Blend(weight=1.0)
    q0 = arm.q_centre_rad
    be.inner.reset(q0)
    first = _reach(arm, q0, np.array([0.6, 0.3, 0.0, 0.4, 0.0, 0.0, 0.0]))
    second = _reach(arm, q0, np.array([0.2, 0.1, 0.0, 0.1, 0.0, 0.0, 0.0]))
    m = _manager(arm, be, reaches=[first, second])
    _ticks(m, 20)
    assert m.state is ArmState.REACHING and m.reach is first
    first.cancel.set()
    _ticks(m, 1)
    assert m.state in (ArmState.STOPPING, ArmState.HOLDING) and not m.latch.active
    assert m.ended[0][1].reason == "cancelled"
    _ticks(m, 600)
    assert [o.reason for _, o in m.ended] == ["cancelled", "success"] and not m.latch.active


def test_a_stop_while_idle_safe_stops_and_keeps_holding_the_captured_pose(arm):
    be = Blend(weight=1.0)
    q0 = arm.q_centre_rad
    be.inner.reset(q0)
    m = _manager(arm, be)
    _ticks(m, 3)
    m.loop.stop_event.set()
    m.latch.latch("stopped")
    n = len(be.sent)
    _ticks(m, 10)
    assert m.state is ArmState.FAULTED and len(be.sent) == n + 10  # never uncommanded
    for _, cmd in be.sent[n:]:
        np.testing.assert_allclose(cmd.q_target_rad, q0, atol=1e-12)
        np.testing.assert_allclose(cmd.kp_nm_per_rad, SAFE_STOP_KP_NM_PER_RAD)
    m.latch.reset()
    _ticks(m, 2)
    assert m.state is ArmState.HOLDING and not m.loop.stop_event.is_set()


def test_a_simulator_latched_before_start_engages_after_a_slow_reset(arm):
    """A simulator steps only when commanded, so a released one's state never gets a new
    ``seq``: that is not a stale robot. Found in CI: a service restarted faulted
    (``died_mid_trial``) re-latched ``stale_state`` after ``/reset`` when the reset's
    SQLite write took more than 30 ms between the guards' reset and the latch's."""
    be = KinematicBackend()
    be.reset(arm.q_centre_rad)
    m = _manager(arm, be)
    m.latch.latch("died_mid_trial")
    _ticks(m, 10)  # 100 ms released and latched: nothing written, the same sample each tick
    assert m.state is ArmState.RELEASED
    m.loop.safety.reset()
    _ticks(m, 5)  # the operator's reset is slow between its steps
    m.latch.reset()
    _ticks(m, 3)
    assert not m.latch.active, m.latch.reason
    assert m.state is ArmState.HOLDING


def test_faulted_sends_nothing_to_a_silent_robot_and_recaptures_when_it_talks_again(arm):
    be = Blend(weight=1.0)
    q0 = arm.q_centre_rad
    be.inner.reset(q0)
    m = _manager(arm, be)
    _ticks(m, 2)
    m.latch.latch("stopped")
    _ticks(m, 2)
    be.age_s = 1.0  # silent
    n = len(be.sent)
    _ticks(m, 20)
    assert len(be.sent) == n
    q_moved = q0 + 0.2  # meanwhile the robot's own controller moved the arm
    be.inner.reset(q_moved)
    be.age_s = 0.0
    _ticks(m, 3)
    assert len(be.sent) == n + 3 and m.state is ArmState.FAULTED
    np.testing.assert_allclose(be.sent[-1][1].q_target_rad, q_moved, atol=1e-12)  # no step back to q0


def test_a_weight_left_by_a_previous_process_is_not_touched_until_engage_and_then_not_ramped_from_zero(arm):
    """A restart (weight 1 restored) with a fault latched: nothing is sent, reset or not,
    until an engage; the engage then holds at once (no ramp from 0.01, which would step)."""
    be = Blend(weight=1.0)
    q0 = arm.q_centre_rad
    be.inner.reset(q0)
    m = _manager(arm, be, engage=False)
    m.latch.latch("died_mid_trial")
    _ticks(m, 50)
    assert be.sent == [] and m.state is ArmState.RELEASED
    m.latch.reset()
    _ticks(m, 50)
    assert be.sent == []
    m.request_engage()
    _ticks(m, 3)
    assert m.state is ArmState.HOLDING and [w for w, _ in be.sent] == [1.0] * 3
    np.testing.assert_allclose(be.sent[0][1].q_target_rad, q0, atol=1e-12)


def test_a_robot_restart_while_faulted_ends_in_released(arm):
    be = Blend(weight=1.0)
    be.inner.reset(arm.q_centre_rad)
    m = _manager(arm, be)
    _ticks(m, 2)
    m.latch.latch("stale_state")
    _ticks(m, 2)
    be.arm_sdk_weight = 0.0  # what the robot link reports once the robot's tick restarted
    _ticks(m, 1)
    assert m.state is ArmState.RELEASED
    n = len(be.sent)
    _ticks(m, 10)
    assert len(be.sent) == n


def test_shutdown_cancels_the_reach_ramps_out_and_returns(arm):
    be = Blend(weight=0.0)
    q0 = arm.q_centre_rad
    be.inner.reset(q0)
    m = _manager(arm, be)
    stop = threading.Event()
    t = threading.Thread(target=m.run, args=(stop,))
    t.start()
    try:
        reach = _reach(arm, q0, np.array([0.6, 0.3, 0.0, 0.4, 0.0, 0.0, 0.0]),
                       LoopConfig(success_position_m=1e-6, max_ticks=100_000))
        m.queue.append(reach)
        m.wake()
        for _ in range(500):
            if m.state is ArmState.REACHING:
                break
            threading.Event().wait(0.01)
        assert m.state is ArmState.REACHING
    finally:
        stop.set()
        m.wake()
        t.join(10.0)
    assert not t.is_alive()
    assert m.ended[0][1].reason == "cancelled"
    assert m.state is ArmState.RELEASED and be.arm_sdk_weight == 0.0
    weights = [w for w, _ in be.sent]
    assert weights[-1] == 0.0 and np.all(np.diff(weights[-100:]) < 0)  # a ramp out, tick by tick


def test_weight_file_survives_a_reopen_and_believes_only_the_same_boot(tmp_path):
    f = WeightFile(tmp_path / "w.bin")
    assert f.read() is None
    f.write(1.0, 50_000)
    f.close()
    saved = WeightFile(tmp_path / "w.bin").read()
    assert saved.weight == 1.0 and saved.tick_ms == 50_000 and saved.seq == 1
    later_ns = saved.unix_ns + 5_000_000_000  # 5 s of downtime
    assert same_boot(saved, 55_000, later_ns)
    assert not same_boot(saved, 3_000, later_ns)  # rebooted: counting from 0 again
    assert not same_boot(saved, 50_000, later_ns)  # the tick stood still: not the same robot clock
    assert not same_boot(SavedWeight(1.0, 50_000, later_ns + 10**10, 1), 55_000, later_ns)  # saved in the future
    (tmp_path / "junk.bin").write_bytes(b"\xff" * 64)
    assert WeightFile(tmp_path / "junk.bin").read() is None


def test_a_wake_right_after_a_lockstep_idle_timeout_is_not_lost(arm):
    """Lock-step idle: the manager waits for a wake; a reach queued and woken just as that
    wait times out must still start (a clear() after the timeout lost it: the reach sat
    queued until the next request)."""
    m = _manager(arm, KinematicBackend(), engage=True)
    q0 = m.backend.read_state().q_rad.copy()

    class LateWake(threading.Event):
        """wait() times out, and the client's reach and wake() land right after it."""

        armed = False

        def wait(self, timeout=None):
            woke = super().wait(0.001)
            if not woke and self.armed:
                self.armed = False
                m.queue.append(_reach(arm, q0, np.array([0.2, 0.1, 0.0, 0.2, 0.0, 0.0, 0.0])))
                self.set()
            return woke

    m._wake = LateWake()
    stop = threading.Event()
    th = threading.Thread(target=m.run, args=(stop,), daemon=True)
    th.start()
    deadline = time.monotonic() + 10.0
    while m.state is not ArmState.HOLDING and time.monotonic() < deadline:
        time.sleep(0.01)
    time.sleep(0.1)  # idle: the manager waits for a wake
    m._wake.armed = True
    while not m.ended and time.monotonic() < deadline:
        time.sleep(0.01)
    stop.set()
    m.wake()
    th.join(5.0)
    assert m.ended and m.ended[0][1].status == "succeeded"
