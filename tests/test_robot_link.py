"""End to end over loopback Zenoh: ZenohRobotBackend <-> the MuJoCo robot emulator.

The emulator runs in a background thread on a free loopback port; the backend connects
to it as a peer. Real time: the control loop runs with RealTimeClock.
"""

from __future__ import annotations

import socket
import threading
import time

import numpy as np
import pytest

import zenoh  # noqa: E402  (a core dependency: missing means a broken install)

from arm.ik import solve_ik  # noqa: E402
from policy_runtime.driver import SimulatedSession, run_reach
from hw_interface import Backend, BackendError  # noqa: E402
from policy_runtime.controllers import MinJerkController, ReachTarget  # noqa: E402
from policy_runtime.energy import build_power_model  # noqa: E402
from policy_runtime.loop import ControlLoop, LoopConfig, RealTimeClock  # noqa: E402
from robot_link import hg_codec as hg  # noqa: E402
from robot_link import errors as link_errors  # noqa: E402
from robot_link import robot_backend as rb  # noqa: E402
from robot_link.link_config import RobotLinkConfig  # noqa: E402
from robot_link import transport as tr  # noqa: E402
from safety.guards import STALE_STATE_MAX_AGE_S  # noqa: E402
from safety.pipeline import FaultLatch, SafetyPipeline  # noqa: E402
from sim_backend.emulator_config import EmulatorConfig  # noqa: E402
from sim_backend.robot_emulator import RobotEmulator  # noqa: E402
from hw_interface import JointCommand, JointState  # noqa: E402
from tests.realtime_helpers import PauseWitness, raise_priority  # noqa: E402

#: Start pose of the emulated arm [rad]: elbow bent, inside every joint range.
Q0_RAD = (0.2, 0.3, 0.0, 0.8, 0.0, 0.0, 0.0)
#: This machine (a 2-core VM) pauses processes for real: a bare 1 ms sleep loop on an
#: otherwise idle machine sees 13 gaps > 30 ms in 30 s (max 52 ms), a spinning loop the
#: same (``benchmarks/bench_host_jitter.py``). Each pause trips the (correct) 30 ms
#: stale-state watchdog, or delays its trip. The stale-trip test therefore keeps its
#: exposure short (the emulator is killed 0.1 s into the trial) and repeats an attempt
#: spoiled by a pause (a trip before the kill, or a pause seen by
#: :class:`tests.realtime_helpers.PauseWitness` between the last sample and the trip),
#: at most this often [-] (up to ~40 % of attempts are spoiled here: 0.4**12 ~ 2e-5).
STALL_RETRIES = 12
#: Trip latency allowed beyond the 30 ms limit [s]: the wake-up of the loop's sleep
#: (~0.1 ms; 30.1-30.4 ms measured), the GIL and one state read, with room for the
#: few-ms pauses this VM has several of per second under load (a trip at the next 10 ms
#: tick instead of the deadline is caught by the event's ``trigger``).
TRIP_JITTER_S = 0.008
#: Time from the trial's start to the kill of the emulator in the stale-trip test [s].
KILL_AFTER_S = 0.1
#: Watchdog limit of the tests that exercise the command/state path and not the
#: watchdog [s]: above this VM's longest pauses (see above), so that a pause does not
#: abort a reach that tests something else. The 30 ms default is what the stale-trip
#: test and ``test_zenoh_service`` (the service as deployed) run with.
PATH_TEST_MAX_AGE_S = 0.25
#: Steady stream before a stale-trip attempt: no sample older than this [s] ...
STEADY_MAX_AGE_S = 0.012
#: ... for this long [s] (the emulator's first second after start is bursty).
STEADY_FOR_S = 0.3


def _free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class EmulatorThread:
    """The emulator served from a background thread until :meth:`stop`."""

    def __init__(self, endpoint: str, q0_rad=Q0_RAD) -> None:
        self.emulator = RobotEmulator(EmulatorConfig(link=tr.LinkConfig(mode="peer", listen_endpoints=(endpoint,)),
                                                     q0_rad=q0_rad))
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self.emulator.run, args=(self._stop,), daemon=True)
        self.thread.start()
        if not self.emulator.ready.wait(10.0):
            raise RuntimeError("emulator did not start")

    def stop(self) -> None:
        self._stop.set()
        self.thread.join(5.0)


class EmulatorProcess:
    """The emulator as its own process (``g1reach sim``), as deployed: no GIL shared with
    the control loop, so the stale-state timing measures the link, not the test process."""

    def __init__(self, endpoint: str, q0_rad=Q0_RAD) -> None:
        import subprocess
        import sys

        self.proc = subprocess.Popen([sys.executable, "-m", "cli.main", "sim", "--zenoh-listen", endpoint,
                                      "--q0", *[str(x) for x in q0_rad]],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, preexec_fn=raise_priority)

    def stop(self) -> None:
        self.proc.kill()  # like a crashed robot PC process: no goodbye
        self.proc.wait(10.0)


@pytest.fixture()
def emulator_proc(endpoint):
    emu = EmulatorProcess(endpoint)
    yield emu
    if emu.proc.poll() is None:
        emu.stop()


@pytest.fixture()
def backend_proc(endpoint, emulator_proc):
    b = rb.ZenohRobotBackend(RobotLinkConfig(mode="peer", connect_endpoints=(endpoint,), arm_sdk_ramp_s=0.2))
    yield b
    b.close()


@pytest.fixture()
def endpoint():
    return f"tcp/127.0.0.1:{_free_tcp_port()}"


@pytest.fixture()
def emulator(endpoint):
    emu = EmulatorThread(endpoint)
    yield emu
    emu.stop()


@pytest.fixture()
def backend(endpoint, emulator):
    # outage_s above this VM's pauses too (see PATH_TEST_MAX_AGE_S): a pause must not
    # drop the arm_sdk weight in the tests of the command/state path
    b = rb.ZenohRobotBackend(RobotLinkConfig(mode="peer", connect_endpoints=(endpoint,), arm_sdk_ramp_s=0.2,
                                                outage_s=PATH_TEST_MAX_AGE_S))
    yield b
    b.close()


def _loop(backend, arm, max_ticks=300, max_age_s=STALE_STATE_MAX_AGE_S):
    return ControlLoop(backend, arm, SafetyPipeline.for_arm(arm, max_age_s=max_age_s), FaultLatch(),
                       build_power_model(arm), LoopConfig(gravity_feedforward=True, max_ticks=max_ticks),
                       RealTimeClock())


def _ramp_in(backend, duration_s=None, attempts=3):
    """``backend.ramp_in``; a ramp stopped by a pause of this VM longer than outage_s is
    repeated, once the next sample has shown that gap as a counted outage."""
    for _ in range(attempts):
        outages = backend.stats()["outages"]
        try:
            return backend.ramp_in(duration_s)
        except link_errors.StaleStateError as exc:
            backend.wait_for_state(15.0)  # the next sample counts the gap
            assert backend.stats()["outages"] > outages, f"ramp stopped without an outage: {exc}"
            print(f"ramp_in stopped by a pause ({exc}); repeated")
    raise AssertionError(f"ramp_in stopped by pauses {attempts} times")


def _ms(pauses):
    """Durations of witnessed pauses [ms], for the log."""
    return [round((b - a) * 1e3, 1) for a, b in pauses]


def _wait_steady_stream(backend, timeout_s=20.0):
    """Until the state stream has been steady (every 1 ms poll sees a sample younger
    than :data:`STEADY_MAX_AGE_S`) for :data:`STEADY_FOR_S`; returns the wait [s]."""
    t0 = time.monotonic()
    steady_since = t0
    while True:
        now = time.monotonic()
        if not backend.state_age_s() < STEADY_MAX_AGE_S:  # nan before the first sample
            steady_since = now
        elif now - steady_since >= STEADY_FOR_S:
            return now - t0
        if now - t0 > timeout_s:
            raise TimeoutError(f"state stream not steady within {timeout_s} s (age {backend.state_age_s()} s)")
        time.sleep(0.001)


def _target(arm, q_start, dq):
    q_goal = np.clip(q_start + np.asarray(dq), arm.q_min_rad + 0.1, arm.q_max_rad - 0.1)
    p, R = arm.fk(q_goal)
    return ReachTarget(p, R, solve_ik(arm, p, R, q_init_rad=q_start, seed=0).q_rad)


def test_config_validation():
    with pytest.raises(tr.LinkConfigError):
        RobotLinkConfig(listen_endpoints=("tcp/0.0.0.0:7447",))
    with pytest.raises(tr.LinkConfigError):
        RobotLinkConfig(command_topic="rt/arm_sdk")
    with pytest.raises(tr.LinkConfigError):
        RobotLinkConfig(key_prefix="/bad")
    with pytest.raises(tr.LinkConfigError):
        RobotLinkConfig(stale_limit_s=0.0)
    assert RobotLinkConfig(key_prefix="g1").key(hg.TOPIC_LOWSTATE) == "g1/rt/lowstate"
    assert RobotLinkConfig(command_topic="lowcmd").command_key == "rt/lowcmd"
    assert issubclass(link_errors.RobotLinkError, BackendError)


@pytest.mark.timeout(60)
def test_reach_trial_through_control_loop(arm, backend, emulator):
    assert isinstance(backend, Backend)
    s = backend.wait_for_state(10.0)
    assert set(vars(s)) == set(JointState.__dataclass_fields__)
    np.testing.assert_allclose(s.q_rad, Q0_RAD, atol=0.05)
    assert backend.mode_machine == hg.MODE_MACHINE_29DOF
    backend.reset(s.q_rad)  # already there: accepted
    with pytest.raises(link_errors.ResetRefusedError) as exc:
        backend.reset(s.q_rad + 0.3)  # a robot cannot teleport
    assert exc.value.error_rad == pytest.approx(0.3, abs=0.02)  # the arm settles meanwhile
    hold = JointCommand.hold(s.q_rad, np.full(7, 50.0), np.full(7, 1.5))
    with pytest.raises(link_errors.ArmSdkNotEngagedError):
        backend.write_command(hold)  # weight 0 before ramp_in
    with pytest.raises(link_errors.RobotCommandError) as bad:
        backend.write_command(JointCommand.hold(np.full(7, np.nan), np.ones(7), np.ones(7)))
    assert bad.value.problem == "non_finite" and bad.value.index == 0

    assert backend.ramp_in() == 20  # 0.2 s at 10 ms
    assert backend.arm_sdk_weight == 1.0
    loop = _loop(backend, arm, max_age_s=PATH_TEST_MAX_AGE_S)  # the path, not the watchdog, is tested
    target = _target(arm, backend.read_state().q_rad, [0.3, 0.2, -0.2, 0.3, 0.1, 0.1, 0.0])
    out = run_reach(loop, MinJerkController(arm.dq_max_rad_s[0], loop.config.dt_s), target)
    assert out.success, (out.reason, out.final_position_error_m, out.safety_events)
    assert out.energy_j > 0.0
    assert backend.ramp_out() == 20 and backend.arm_sdk_weight == 0.0

    time.sleep(0.05)
    es, bs = emulator.emulator.stats(), backend.stats()
    assert es["bad_crc"] == es["malformed"] == es["non_finite"] == 0
    # every command arrived (applied, or replaced by a newer one within the same 2 ms physics step)
    assert es["applied"] + es["replaced"] >= out.ticks and bs["commands_sent"] >= out.ticks + 40
    assert bs["malformed"] == 0 and bs["received"] > 0 and bs["dropped"] > 0  # 500 Hz read at 100 Hz


@pytest.mark.timeout(90)
def test_emulator_stop_trips_stale_state_then_recovers(arm, endpoint, backend_proc, emulator_proc):
    backend, emulator = backend_proc, emulator_proc
    loop = _loop(backend, arm)
    emulators = [emulator]
    witness = PauseWitness()
    try:
        for _attempt in range(STALL_RETRIES):
            backend.wait_for_state(15.0)
            _wait_steady_stream(backend)
            if backend.arm_sdk_weight < 1.0:
                _ramp_in(backend)
            s = backend.read_state()
            target = _target(arm, s.q_rad, [-1.0, 0.8, 0.6, -0.6, 0.5, 0.5, 0.5])  # ~1.5 s reach
            stopped_at = []
            emu = emulators[-1]
            late_before = backend.stats()["late"]
            timer = threading.Timer(KILL_AFTER_S, lambda: (stopped_at.append(time.monotonic()), emu.stop()))
            out = run_reach(loop, MinJerkController(arm.dq_max_rad_s[0], loop.config.dt_s), target,
                                 on_start=timer.start)
            timer.join()
            assert out.status == "aborted" and out.reason == "stale_state", out.reason
            assert loop.latch.active and loop.latch.reason == "stale_state"
            latched_at_s, last_sample_s = loop.latch.fault.latched_at_s, backend.last_sample_monotonic_s
            trip_latency_s = latched_at_s - last_sample_s
            if latched_at_s <= stopped_at[0] or trip_latency_s < STALE_STATE_MAX_AGE_S:
                # A trip before the kill, or one that a sample arriving less than 30 ms
                # before it (or after it) cannot have caused, came from a gap before the
                # kill. That is only right when the stream really went quiet for 30 ms:
                # the backend saw such a gap on arrival, or this process was paused for
                # most of the limit just before the trip.
                stream_gap = backend.stats()["late"] > late_before
                paused = witness.paused_between(latched_at_s - STALE_STATE_MAX_AGE_S - 0.005, latched_at_s,
                                                min_s=0.02)
                print(f"attempt {_attempt}: trip {(latched_at_s - stopped_at[0]) * 1e3:.1f} ms after the kill, "
                      f"{trip_latency_s * 1e3:.1f} ms after the last sample: not the kill's; gap > 30 ms in the "
                      f"stream: {stream_gap}; pauses {_ms(paused)} ms")
                assert stream_gap or paused, "stale-state trip without a 30 ms gap in the stream: a false trip"
            else:
                # a pause in the 30 ms after the last sample may have delayed a correct trip;
                # one shorter than this cannot push it past the bound
                pauses = witness.paused_between(last_sample_s, last_sample_s + STALE_STATE_MAX_AGE_S + TRIP_JITTER_S,
                                                min_s=TRIP_JITTER_S - 0.001)
                print(f"attempt {_attempt}: trip {(latched_at_s - stopped_at[0]) * 1e3:.1f} ms after the kill, "
                      f"{trip_latency_s * 1e3:.1f} ms after the last sample; pauses {_ms(pauses)} ms")
                if not pauses:
                    break
            # A pause of this VM spoiled the attempt: restart the emulator and repeat.
            loop.latch.reset()
            emulators.append(EmulatorProcess(endpoint, q0_rad=tuple(s.q_rad)))
        else:
            pytest.fail(f"starved in all {STALL_RETRIES} attempts")
        print(f"stale-state trip {trip_latency_s * 1e3:.1f} ms after the last received sample")
        # The loop wakes when the last sample turns 30 ms old (between ticks) and trips
        # there: at 30 ms plus the wake-up, not at the next 10 ms tick.
        assert STALE_STATE_MAX_AGE_S <= trip_latency_s <= STALE_STATE_MAX_AGE_S + TRIP_JITTER_S
        assert out.safety_events[0]["trigger"] == "deadline"
        with pytest.raises(BackendError):
            run_reach(loop, MinJerkController(arm.dq_max_rad_s[0], loop.config.dt_s), target)  # latched

        seq_before = backend.read_state().seq
        outages_before = backend.stats()["outages"]
        restarts_before = backend.stats()["robot_restarts"]  # a retry above may have restarted one already
        emulators.append(EmulatorProcess(endpoint, q0_rad=tuple(s.q_rad)))
        loop.latch.reset()
        fresh = backend.wait_for_state(15.0)  # zenoh re-connects the peer (~1 s retry period)
        assert fresh.seq > seq_before  # wait_for_state returns a sample no older than the stale limit
        assert backend.stats()["outages"] > outages_before
        # a restarted robot counts its tick from 0: seen as a restart when the new tick is
        # below the last one (the killed emulator had run longer than the new one so far)
        restarted = backend.stats()["robot_restarts"] == restarts_before + 1
        assert backend.arm_sdk_weight == (0.0 if restarted else 1.0)  # restart: no weight; else the last sent
        if restarted:
            # the session is the service's manager: it ramps the blend in from 0 before the
            # reach (a write at weight 0 without the ramp is refused: ramp_in), then reaches
            again = run_reach(loop, MinJerkController(arm.dq_max_rad_s[0], loop.config.dt_s), target)
            assert again.status == "succeeded", (again.reason, again.safety_events)
        assert backend.arm_sdk_weight == 1.0
    finally:
        witness.close()
        for emu in emulators[1:]:
            emu.stop()


@pytest.mark.timeout(60)
def test_bad_crc_lowcmd_is_dropped_and_counted(endpoint, emulator):
    session = tr.open_session(tr.LinkConfig(mode="peer", connect_endpoints=(endpoint,)))
    try:
        pub = tr.BytesPublisher(session, hg.TOPIC_LOWCMD)
        cmd = hg.left_arm_command(np.full(7, 1.0), np.zeros(7), np.zeros(7), np.full(7, 100.0), np.ones(7),
                                  motor_mode=1)
        good = hg.encode_low_cmd(cmd)
        bad = bytearray(good)
        bad[-4:] = (int.from_bytes(good[-4:], "little") ^ 0xDEADBEEF).to_bytes(4, "little")
        deadline = time.monotonic() + 10.0
        while emulator.emulator.stats()["bad_crc"] == 0 and time.monotonic() < deadline:
            pub.put(bytes(bad))
            pub.put(good[:-1])  # truncated: malformed
            time.sleep(0.01)
        time.sleep(0.05)
        st = emulator.emulator.stats()
        assert st["bad_crc"] >= 1 and st["malformed"] >= 1
        assert st["applied"] == 0 and st["received"] == st["bad_crc"] + st["malformed"]
        q = emulator.emulator.sim.read_state().q_rad
        np.testing.assert_allclose(q, Q0_RAD, atol=0.05)  # the bad command did not drive the arm to 1 rad
        pub.close()
    finally:
        session.close()


@pytest.mark.timeout(60)
def test_malformed_lowstate_is_counted_and_harmless(endpoint, emulator):
    # Peers do not route for each other (gossip scouting off): the backend connects to
    # the emulator and to the test's own session, which publishes the bad payloads.
    test_endpoint = f"tcp/127.0.0.1:{_free_tcp_port()}"
    session = tr.open_session(tr.LinkConfig(mode="peer", listen_endpoints=(test_endpoint,)))
    backend = rb.ZenohRobotBackend(RobotLinkConfig(connect_endpoints=(endpoint, test_endpoint)))
    try:
        backend.wait_for_state(10.0)
        pub = tr.BytesPublisher(session, hg.TOPIC_LOWSTATE)
        deadline = time.monotonic() + 10.0
        while backend.stats()["malformed"] < 3 and time.monotonic() < deadline:
            pub.put(b"\x00\x01\x00\x00garbage")  # too short
            pub.put(b"\x01\x00" + bytes(hg.LOW_STATE_PAYLOAD_SIZE - 2))  # big-endian header
            pub.put(b"")
            time.sleep(0.01)
        assert backend.stats()["malformed"] >= 3
        assert backend.last_error is not None
        seq = backend.read_state().seq
        s = backend.wait_for_state(1.0)
        time.sleep(0.02)
        s = backend.read_state()
        assert s.seq > seq and np.all(np.isfinite(s.q_rad))
        np.testing.assert_allclose(s.q_rad, Q0_RAD, atol=0.05)
        pub.close()
    finally:
        backend.close()
        session.close()


def test_no_state_raises_backend_error():
    port = _free_tcp_port()  # nobody there: a peer session opens and retries in the background
    with rb.ZenohRobotBackend(RobotLinkConfig(connect_endpoints=(f"tcp/127.0.0.1:{port}",))) as b:
        with pytest.raises(link_errors.NoStateError):
            b.read_state()
        with pytest.raises(link_errors.NoStateError) as exc:
            b.wait_for_state(0.05)
        assert isinstance(exc.value, BackendError) and exc.value.received == 0
    with pytest.raises(link_errors.RobotLinkClosedError):
        b.read_state()


@pytest.mark.timeout(60)
def test_lowcmd_topic_under_key_prefix():
    endpoint = f"tcp/127.0.0.1:{_free_tcp_port()}"
    emu = RobotEmulator(EmulatorConfig(link=tr.LinkConfig(mode="peer", listen_endpoints=(endpoint,)),
                                       key_prefix="g1", q0_rad=Q0_RAD))
    stop = threading.Event()
    thread = threading.Thread(target=emu.run, args=(stop,), daemon=True)
    thread.start()
    try:
        with rb.ZenohRobotBackend(RobotLinkConfig(connect_endpoints=(endpoint,), key_prefix="g1",
                                                     command_topic="lowcmd")) as b:
            s = b.wait_for_state(10.0)
            assert b.ramp_in() == 0 and b.arm_sdk_weight == 1.0  # no blend on rt/lowcmd
            q_goal = s.q_rad + 0.1
            cmd = JointCommand.hold(q_goal, np.full(7, 50.0), np.full(7, 1.5))
            t_end = time.monotonic() + 0.5
            while time.monotonic() < t_end:
                b.write_command(cmd)
                time.sleep(0.01)
            q = b.read_state().q_rad
            assert np.all(np.abs(q - q_goal) < np.abs(s.q_rad - q_goal))  # every joint moved towards it
            assert emu.stats()["applied"] > 10
    finally:
        stop.set()
        thread.join(5.0)
