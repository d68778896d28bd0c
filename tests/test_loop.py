"""The 100 Hz loop: fixed order, safety on every tick, safe stop and latched faults."""

import threading

import numpy as np
import pytest

from arm.ik import solve_ik
from policy_runtime.driver import SimulatedSession, run_reach
from hw_interface import Backend, BackendError, JointState
from policy_runtime.controllers import ControlOutput, MinJerkController, ReachTarget
from policy_runtime.energy import build_power_model
from policy_runtime.loop import ControlLoop, LoopConfig, SimulatedClock
from safety.clamp import SAFE_STOP_KD_NM_S_PER_RAD, SAFE_STOP_KP_NM_PER_RAD
from safety.pipeline import FaultLatch, SafetyPipeline
from sim_backend.kinematic import KinematicBackend
from sim_backend.mujoco_backend import MujocoBackend


#: Reads before a reach's tick 0: ``run_reach`` drives the service's manager, which engages
#: at its first tick (one read, one hold command at loop time 0); the reach's tick k is then
#: the backend's read k + 2, at loop time (k + 1) dt.
ENGAGE_READS = 1


class FaultyBackend:
    """A real backend whose reads are corrupted from tick ``at`` on (isolates one guard)."""

    def __init__(self, inner, at: int, corrupt) -> None:
        self.inner, self.at, self.corrupt = inner, at, corrupt
        self.name, self.dt_s = inner.name, inner.dt_s
        self.reads = 0
        self.commands = []
        self.frozen = None

    def read_state(self):
        s = self.inner.read_state()
        self.reads += 1
        if self.reads > self.at:
            if self.frozen is None:
                self.frozen = s
            return self.corrupt(s, self.frozen)
        return s

    def write_command(self, cmd):
        self.commands.append(cmd)
        self.inner.write_command(cmd)

    def reset(self, q):
        self.inner.reset(q)

    def close(self):
        self.inner.close()


def _replace(s, **kw):
    d = dict(q_rad=s.q_rad, dq_rad_s=s.dq_rad_s, tau_nm=s.tau_nm, stamp_s=s.stamp_s, seq=s.seq)
    d.update(kw)
    return JointState(**d)


@pytest.fixture()
def target(arm):
    q0 = arm.q_centre_rad
    q_goal = q0 + np.array([0.6, 0.3, -0.4, 0.5, 0.2, 0.1, -0.2])
    p, R = arm.fk(q_goal)
    sol = solve_ik(arm, p, R, q_init_rad=q0)
    return q0, ReachTarget(p, R, sol.q_rad)


def _loop(arm, backend, **cfg):
    return ControlLoop(backend, arm, SafetyPipeline.for_arm(arm), FaultLatch(), build_power_model(arm),
                       LoopConfig(**cfg), SimulatedClock())


def test_backends_satisfy_the_protocol():
    assert isinstance(KinematicBackend(), Backend)
    assert isinstance(MujocoBackend(), Backend)


@pytest.mark.parametrize("backend_cls", [KinematicBackend, MujocoBackend])
def test_reach_succeeds_with_energy(arm, target, backend_cls):
    q0, tgt = target
    be = backend_cls()
    be.reset(q0)
    loop = _loop(arm, be)
    out = run_reach(loop, MinJerkController(2.5, 0.01), tgt)
    assert out.success and out.reason == "success"
    assert out.energy_j > 0 and out.final_position_error_m < 0.04
    assert sum(out.energy_terms_j.values()) == pytest.approx(out.energy_j)
    assert not loop.latch.active
    assert max(out.peak_torque_nm[:5]) <= 25.0 + 1e-9 and max(out.peak_torque_nm[5:]) <= 5.0 + 1e-9


CORRUPTIONS = {
    "joint_limit": lambda s, f: _replace(s, q_rad=np.where(np.arange(7) == 3, 2.5, s.q_rad)),
    "joint_velocity": lambda s, f: _replace(s, dq_rad_s=np.where(np.arange(7) == 1, 20.0, s.dq_rad_s)),
    "non_finite": lambda s, f: _replace(s, dq_rad_s=np.where(np.arange(7) == 2, np.nan, s.dq_rad_s)),
    "stale_state": lambda s, f: f,  # the backend stops updating
}


@pytest.mark.parametrize("reason", list(CORRUPTIONS))
def test_each_guard_trips_and_the_loop_safe_stops(arm, target, reason):
    q0, tgt = target
    be = FaultyBackend(MujocoBackend(), at=20, corrupt=CORRUPTIONS[reason])
    be.reset(q0)
    loop = _loop(arm, be)
    out = run_reach(loop, MinJerkController(2.5, 0.01), tgt)
    assert out.status == "aborted" and out.reason == reason
    assert loop.latch.active and loop.latch.reason == reason
    assert out.safety_events and out.safety_events[0]["reason"] == reason
    stop = be.commands[-1]  # safe stop: hold with damping
    np.testing.assert_array_equal(stop.dq_cmd_rad_s, 0.0)
    np.testing.assert_allclose(stop.kp_nm_per_rad, SAFE_STOP_KP_NM_PER_RAD)
    np.testing.assert_allclose(stop.kd_nm_s_per_rad, SAFE_STOP_KD_NM_S_PER_RAD)
    if reason == "joint_limit":
        assert out.safety_events[0]["joint"] == "left_elbow_joint"
    # a latched fault refuses new trials until an explicit reset
    with pytest.raises(BackendError):
        run_reach(loop, MinJerkController(2.5, 0.01), tgt)
    loop.latch.reset()


def test_stale_backend_trips_within_30_ms_of_loop_time(arm, target):
    q0, tgt = target
    be = FaultyBackend(KinematicBackend(), at=10 + ENGAGE_READS, corrupt=CORRUPTIONS["stale_state"])
    be.reset(q0)
    loop = _loop(arm, be)
    out = run_reach(loop, MinJerkController(2.5, 0.01), tgt)
    # last new sample at tick 10 (t = 0.10 s); trip when 30 ms have passed without one
    assert out.reason == "stale_state"
    assert out.ticks == 13
    assert out.safety_events[0]["age_s"] == pytest.approx(0.030, abs=1e-6)


class _OverKinematic:
    """Commands, reset and close go to the wrapped kinematic backend ``self.inner``."""

    def write_command(self, cmd):
        self.inner.write_command(cmd)

    def reset(self, q):
        self.inner.reset(q)

    def close(self):
        self.inner.close()


class ReceivedStampBackend(_OverKinematic):
    """A kinematic backend whose samples carry ``received_s`` = the loop clock at which the
    sample was produced, and that stops producing samples from read ``at`` on."""

    def __init__(self, clock, at: int) -> None:
        self.inner, self.clock, self.at = KinematicBackend(), clock, at
        self.name, self.dt_s = self.inner.name, self.inner.dt_s
        self.reads = 0
        self.frozen = None

    def read_state(self):
        self.reads += 1
        if self.frozen is None:
            s = self.inner.read_state()
            # received 5 ms before the loop reads it (a 500 Hz stream read at 100 Hz)
            s = JointState(s.q_rad, s.dq_rad_s, s.tau_nm, s.stamp_s, s.seq, received_s=self.clock.now() - 0.005)
            if self.reads >= self.at:
                self.frozen = s
            return s
        return self.frozen


class MonotonicSimulatedClock(SimulatedClock):
    """A lock-step clock that claims to be ``time.monotonic()`` (so received_s is used)."""

    is_monotonic = True


@pytest.mark.parametrize("clock_cls, ticks, age_s, latched_at_s", [(MonotonicSimulatedClock, 13, 0.030, 0.135),
                                                                   (SimulatedClock, 13, 0.030, 0.140)])
def test_stale_trip_age_from_received_s_only_on_a_monotonic_clock(arm, target, clock_cls, ticks, age_s,
                                                                  latched_at_s):
    q0, tgt = target
    clock = clock_cls()
    be = ReceivedStampBackend(clock, at=11 + ENGAGE_READS)  # last new sample read at reach tick 10 (t = 0.11 s)
    be.reset(q0)
    loop = ControlLoop(be, arm, SafetyPipeline.for_arm(arm), FaultLatch(), build_power_model(arm), LoopConfig(),
                       clock)
    out = run_reach(loop, MinJerkController(2.5, 0.01), tgt)
    assert out.reason == "stale_state" and out.ticks == ticks
    # monotonic: age from the receive time (0.105 s); the loop wakes when that sample goes
    # stale (0.135 s, between reach ticks 12 and 13) and trips there, at exactly 30 ms;
    # another clock: received_s is ignored and the age counts from the tick that saw it
    assert out.safety_events[0]["age_s"] == pytest.approx(age_s, abs=1e-6)
    assert loop.latch.fault.latched_at_s == pytest.approx(latched_at_s, abs=1e-9)
    assert out.safety_events[0]["trigger"] == ("deadline" if clock_cls is MonotonicSimulatedClock else "tick")


class StreamBackend(_OverKinematic):
    """A kinematic backend behind a state stream with period ``period_s`` on the loop's
    (monotonic, simulated) clock: each read returns the latest sample, whose
    ``received_s`` is the stream time at or before now; no sample after ``silent_from_s``."""

    def __init__(self, clock, period_s: float, silent_from_s: float = float("inf")) -> None:
        self.inner, self.clock, self.period_s, self.silent_from_s = KinematicBackend(), clock, period_s, silent_from_s
        self.name, self.dt_s = self.inner.name, self.inner.dt_s
        self.reads_s: list[float] = []

    def read_state(self):
        now = self.clock.now()
        self.reads_s.append(now)
        n = int(np.floor(min(now, self.silent_from_s) / self.period_s + 1e-9))
        s = self.inner.read_state()
        return JointState(s.q_rad, s.dq_rad_s, s.tau_nm, n * self.period_s, n, received_s=n * self.period_s)


@pytest.mark.parametrize("period_s", [0.002, 0.025, 0.029])
def test_a_slow_but_live_stream_never_trips(arm, target, period_s):
    q0, tgt = target
    clock = MonotonicSimulatedClock()
    be = StreamBackend(clock, period_s)
    be.reset(q0)
    loop = ControlLoop(be, arm, SafetyPipeline.for_arm(arm), FaultLatch(), build_power_model(arm), LoopConfig(),
                       clock)
    out = run_reach(loop, MinJerkController(2.5, 0.01), tgt)
    assert out.reason in ("success", "timeout") and not loop.latch.active, out.safety_events


@pytest.mark.parametrize("silent_from_s", [0.1, 0.1234, 0.2071])
def test_a_silent_stream_trips_at_30_ms_after_its_last_sample(arm, target, silent_from_s):
    q0, tgt = target
    clock = MonotonicSimulatedClock()
    be = StreamBackend(clock, 0.002, silent_from_s)
    be.reset(q0)
    loop = ControlLoop(be, arm, SafetyPipeline.for_arm(arm), FaultLatch(), build_power_model(arm), LoopConfig(),
                       clock)
    out = run_reach(loop, MinJerkController(2.5, 0.01), tgt)
    last_sample_s = np.floor(silent_from_s / 0.002 + 1e-9) * 0.002
    assert out.reason == "stale_state"
    # tripped at the sample's stale deadline, between ticks, not at the next 10 ms tick
    assert loop.latch.fault.latched_at_s == pytest.approx(last_sample_s + 0.030, abs=1e-9)
    assert out.safety_events[0]["age_s"] == pytest.approx(0.030, abs=1e-9)
    assert out.safety_events[0]["trigger"] == "deadline"  # also when the moment falls on a tick (0.1 s)
    assert be.reads_s[-1] == pytest.approx(last_sample_s + 0.030, abs=1e-9)  # the read that confirmed it


class NanController(MinJerkController):
    def act(self, tick):
        out = super().act(tick)
        if tick.step_index >= 5:
            return ControlOutput(out.q_target_rad, out.dq_cmd_rad_s, np.full(21, np.nan), np.zeros(7))
        return out


def test_non_finite_observation_trips(arm, target):
    q0, tgt = target
    be = KinematicBackend()
    be.reset(q0)
    loop = _loop(arm, be)
    out = run_reach(loop, NanController(2.5, 0.01), tgt)
    assert out.reason == "non_finite" and out.ticks == 5
    assert out.safety_events[0]["array"] == "observation"


def test_cancel_interrupts_within_one_tick(arm, target):
    q0, tgt = target
    be = MujocoBackend()
    be.reset(q0)
    cancel = threading.Event()
    ticks = []

    def sink(rec):
        ticks.append(rec.tick)
        if rec.tick == 10:
            cancel.set()

    loop = ControlLoop(be, arm, SafetyPipeline.for_arm(arm), FaultLatch(), build_power_model(arm), LoopConfig(),
                       SimulatedClock(), sink)
    out = run_reach(loop, MinJerkController(2.5, 0.01), tgt, cancel=cancel)
    assert out.reason == "cancelled" and out.ticks == 11 and ticks[-1] == 10
    assert not loop.latch.active  # a cancel is not a fault: the arm holds where it came
    np.testing.assert_array_equal(loop.q_hold_rad, out.trace["q"][-1])  # the pose of the last tick it ran


class RecordingClock(SimulatedClock):
    """Each tick 'costs' compute time; deadlines must stay absolute (no drift)."""

    def __init__(self):
        super().__init__(100.0)
        self.deadlines = []

    def now(self):
        self.t_s += 0.0033  # 3.3 ms of compute between reads of the clock
        return self.t_s

    def sleep_until(self, t_s):
        self.deadlines.append(t_s)
        super().sleep_until(t_s)


def test_deadlines_are_absolute(arm, target):
    q0, tgt = target
    be = KinematicBackend()
    be.reset(q0)
    clock = RecordingClock()
    loop = ControlLoop(be, arm, SafetyPipeline.for_arm(arm), FaultLatch(), build_power_model(arm),
                       LoopConfig(max_ticks=50, success_position_m=1e-6), clock)
    out = run_reach(loop, MinJerkController(2.5, 0.01), tgt)
    d = np.array(clock.deadlines)
    np.testing.assert_allclose(np.diff(d), 0.01, atol=1e-12)  # t0 + k dt, whatever compute took
    assert out.lateness_s["max"] < 0.01 and out.compute_s["p50"] > 0


def test_torque_clamp_holds_in_the_loop_on_mujoco(arm, target):
    q0, tgt = target
    be = MujocoBackend()
    be.reset(q0)
    loop = _loop(arm, be, kp_nm_per_rad=400.0, kd_nm_s_per_rad=20.0)  # stiff gains ask for big torques
    out = run_reach(loop, MinJerkController(2.5, 0.01), tgt)
    assert out.clamp_fraction > 0
    tau = out.trace["tau"]
    assert np.all(np.abs(tau) <= arm.torque_limit_nm + 1e-9)


class LateMonotonicClock(MonotonicSimulatedClock):
    """Every sleep ends ``late_s`` after its deadline (a loaded machine)."""

    def __init__(self, late_s: float) -> None:
        super().__init__()
        self.late_s = late_s

    def sleep_until(self, t_s):
        self.t_s = max(self.t_s, t_s + self.late_s)


def test_a_late_wake_past_the_stale_moment_checks_it_at_once(arm, target):
    # last sample 0.102 s, stale at 0.132 s; the tick at 0.13 s (reach tick 12: the engage
    # tick was at 0) wakes 3 ms late (0.133 s), past that moment: the wait checks the sample
    # there (the watchdog's deadline check, late by the machine, not by a tick)
    q0, tgt = target
    clock = LateMonotonicClock(0.003)
    be = StreamBackend(clock, 0.002, silent_from_s=0.1034)
    be.reset(q0)
    loop = ControlLoop(be, arm, SafetyPipeline.for_arm(arm), FaultLatch(), build_power_model(arm), LoopConfig(),
                       clock)
    out = run_reach(loop, MinJerkController(2.5, 0.01), tgt)
    assert out.reason == "stale_state" and out.ticks == 12
    assert out.safety_events[0]["trigger"] == "deadline"
    assert out.safety_events[0]["age_s"] == pytest.approx(0.031, abs=1e-9)


def test_a_trip_at_the_engage_tick_ends_the_reach_unstarted(arm, target):
    """The session's first tick (the engagement) reads and checks the state before any reach:
    a stream that is already bad trips there, and the reach ends aborted with that reason,
    no tick run, the fault latched (what the service records for a reach a fault stops in
    the queue)."""
    q0, tgt = target
    be = FaultyBackend(KinematicBackend(), at=0, corrupt=CORRUPTIONS["joint_limit"])
    be.reset(q0)
    loop = _loop(arm, be)
    out = run_reach(loop, MinJerkController(2.5, 0.01), tgt)
    assert (out.status, out.ticks) == ("aborted", 0)
    assert out.reason == loop.latch.reason == "joint_limit"
    assert out.safety_events and out.safety_events[0]["reason"] == out.reason
    assert be.commands == []  # nothing was commanded
