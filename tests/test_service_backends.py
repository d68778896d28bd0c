"""The service end to end on backends shaped like the robot's link: a blend weight that must
ramp before commands count (rt/arm_sdk), engage and release, and a state stream that can fall
silent; a simulated backend that has no release."""

import threading
import time
import warnings

import numpy as np
import pytest

warnings.filterwarnings("ignore", category=DeprecationWarning)
from fastapi.testclient import TestClient  # noqa: E402

from service.api import create_app  # noqa: E402
from service.settings import load_settings  # noqa: E402
from service.trials import ReachRequest, TrialManager  # noqa: E402
from tests.realtime_helpers import wait_until  # noqa: E402
from tests.service_helpers import reachable_body  # noqa: E402


class BlendBackend:
    """A kinematic arm behind a blend weight like the robot's rt/arm_sdk: ``write_command``
    refuses below weight 1; ``write_blend`` records each ramp command's weight and the
    calling thread."""

    has_blend = True

    def __init__(self) -> None:
        from sim_backend.kinematic import KinematicBackend

        self.inner = KinematicBackend()
        self.name, self.dt_s = "blend", self.inner.dt_s
        self.arm_sdk_weight = 0.0
        self.blends: list[tuple[float, str]] = []  # (weight, thread name) of each write_blend
        self.writes = 0
        self.age_s = 0.0  # what state_age_s() reports

    def read_state(self):
        return self.inner.read_state()

    def write_command(self, cmd) -> None:
        from hw_interface import BackendError

        if self.arm_sdk_weight < 1.0:
            raise BackendError(f"weight {self.arm_sdk_weight}: not engaged")
        self.writes += 1
        self.inner.write_command(cmd)

    def write_blend(self, cmd, weight: float) -> None:
        assert np.shape(cmd.q_target_rad) == (7,) and np.shape(cmd.tau_ff_nm) == (7,)
        self.blends.append((float(weight), threading.current_thread().name))
        self.arm_sdk_weight = float(weight)
        self.writes += 1
        self.inner.write_command(cmd)

    def ramps(self) -> list[str]:
        """The ramps seen: runs of rising (``in``) or falling (``out``) weights."""
        out, prev = [], None
        for w, _ in self.blends:
            if prev is not None and w != prev:
                kind = "in" if w > prev else "out"
                if not out or out[-1] != kind:
                    out.append(kind)
            elif prev is None:
                out.append("in" if w > 0 else "out")
            prev = w
        return out

    def state_age_s(self) -> float:
        return self.age_s

    def wait_for_state(self, timeout_s: float):
        return self.read_state()

    def reset(self, q) -> None:
        self.inner.reset(q)

    def close(self) -> None:
        self.inner.close()


def test_blend_backend_is_engaged_by_the_worker_and_keeps_holding_through_a_fault(tmp_path):
    be = BlendBackend()
    m = TrialManager(load_settings(runs_dir=tmp_path / "runs", realtime=True, telemetry=False, rerun=False,
                                   auto_engage=True), backend=be)
    m.start()
    closed = False
    try:
        worker = "g1reach-control"
        assert wait_until(lambda: m.controller_state() == "holding", 5.0), m.state()
        # the ramp was ticks of the control thread: 100 commands over 1 s, weight rising by 0.01
        weights = [w for w, _ in be.blends]
        assert {t for _, t in be.blends} == {worker} and be.ramps() == ["in"]
        assert len(weights) == 100 and np.allclose(np.diff(weights), 0.01) and weights[-1] == 1.0
        assert wait_until(lambda: be.writes > 110)  # idle holds after the ramp-in, at weight 1
        assert m.readiness()["ready"]
        be.age_s = 0.5  # a live backend's own state age decides /ready's state_fresh
        assert not m.readiness()["checks"]["state_fresh"]
        be.age_s = float("nan")  # never received
        assert not m.readiness()["checks"]["state_fresh"]
        be.age_s = 0.0

        m.stop()  # a fault never releases: the damped hold of the captured pose goes on
        writes = be.writes
        assert wait_until(lambda: be.writes > writes + 5)
        assert be.ramps() == ["in"] and be.arm_sdk_weight == 1.0 and m.controller.state.value == "faulted"
        be.age_s = 1.0  # the robot went quiet: nothing is sent into the silence
        time.sleep(0.05)
        writes = be.writes
        time.sleep(0.2)
        assert be.writes == writes
        be.age_s = 0.0

        m.reset()  # from this (the HTTP) thread: the worker holds again at its next tick
        assert wait_until(lambda: be.writes > writes + 5)
        assert be.ramps() == ["in"] and be.arm_sdk_weight == 1.0 and m.controller_state() == "holding"

        body = reachable_body()
        out, _ = m.submit(ReachRequest(body["position"], body["orientation"], controller="minjerk"))
        rec = m.wait(out["trial_id"], 30.0)
        assert rec.status == "succeeded", (rec.reason, rec.result)
        assert be.ramps() == ["in"]  # engaged throughout: no ramp around a trial

        assert m.request_release()["controller_state"] == "releasing"  # explicit, by an operator
        assert wait_until(lambda: m.controller_state() == "released")
        assert be.ramps() == ["in", "out"] and be.arm_sdk_weight == 0.0
        assert {t for _, t in be.blends} == {worker}
        n = len(be.blends)
        m.close()
        closed = True
        assert len(be.blends) == n  # already released: nothing to ramp out at close
    finally:
        if not closed:
            m.close()


def test_blend_fault_during_the_ramp_holds_at_the_weight_sent_and_reset_ramps_on_from_there(tmp_path):
    """A trip halfway through the engage ramp: the fault hold goes on at the weight last
    sent (no step to 0 or 1); after the reset the ramp continues from that weight."""
    be = BlendBackend()
    m = TrialManager(load_settings(runs_dir=tmp_path / "runs", realtime=True, telemetry=False, rerun=False,
                                   auto_engage=True), backend=be)
    m.start()
    try:
        assert wait_until(lambda: be.arm_sdk_weight >= 0.3)
        m.stop()
        assert wait_until(lambda: m.controller.state.value == "faulted")
        w_fault = be.arm_sdk_weight
        assert 0.3 <= w_fault < 1.0
        n = len(be.blends)
        assert wait_until(lambda: len(be.blends) > n + 10)  # the fault hold goes on, at that weight
        assert {w for w, _ in be.blends[n:]} == {w_fault}
        m.reset()
        assert wait_until(lambda: m.controller_state() == "holding")
        resumed = [w for w, _ in be.blends[n:] if w != w_fault]
        assert resumed and abs(resumed[0] - (w_fault + 0.01)) < 1e-9  # one ramp step on, not from 0
        assert be.ramps() == ["in"]
    finally:
        m.close()


class StreamingBackend:
    """A kinematic arm behind a 500 Hz state stream on ``time.monotonic()``: each read
    returns the latest sample with its receive time (the robot link's ``received_s``);
    after :meth:`silence` no sample comes any more (a robot that went quiet)."""

    PERIOD_S = 0.002

    def __init__(self) -> None:
        from sim_backend.kinematic import KinematicBackend

        self.inner = KinematicBackend()
        self.name, self.dt_s = "stream", self.inner.dt_s
        self.t0_s = time.monotonic()
        self.silent_from_s = float("inf")
        self.last_read_s = float("nan")
        self.commands_after_silence = 0

    def silence(self) -> float:
        """Stop the stream; returns the receive time of the last sample [s]."""
        self.silent_from_s = time.monotonic()
        return self._last_sample_s(self.silent_from_s)

    def _last_sample_s(self, now_s: float) -> float:
        return self.t0_s + np.floor((min(now_s, self.silent_from_s) - self.t0_s) / self.PERIOD_S) * self.PERIOD_S

    def read_state(self):
        from hw_interface import JointState

        s = self.inner.read_state()
        self.last_read_s = now_s = time.monotonic()
        rx = self._last_sample_s(now_s)
        return JointState(s.q_rad, s.dq_rad_s, s.tau_nm, rx, int(round((rx - self.t0_s) / self.PERIOD_S)),
                          received_s=rx)

    def write_command(self, cmd) -> None:
        if time.monotonic() > self.silent_from_s:
            self.commands_after_silence += 1
        self.inner.write_command(cmd)

    def reset(self, q) -> None:
        self.inner.reset(q)

    def close(self) -> None:
        self.inner.close()


@pytest.mark.timeout(120)
def test_a_silent_stream_trips_the_idle_hold_30_ms_after_its_last_sample(tmp_path):
    # Between trials the worker holds the arm; a state that turns stale trips at that
    # moment (not at the next 10 ms idle tick), latches the fault and safe-stops.
    from safety.guards import STALE_STATE_MAX_AGE_S
    from tests.realtime_helpers import PauseWitness

    trip_jitter_s = 0.004  # wake-up, GIL, one read: a trip at the next idle tick exceeds it
    with PauseWitness() as witness:
        for attempt in range(12):  # attempts spoiled by a pause of this VM are repeated
            be = StreamingBackend()
            m = TrialManager(load_settings(runs_dir=tmp_path / f"runs{attempt}", realtime=True, telemetry=False,
                                           rerun=False), backend=be)
            m.start()
            try:
                assert wait_until(lambda: m.counters["idle_ticks"] > 20)
                assert m.readiness()["checks"]["no_fault"]
                # silence 3 ms after an idle tick's read: a check at the idle ticks would
                # trip only 37..39 ms after the last sample (its age is ~27 ms at the 3rd tick)
                read_s = be.last_read_s
                while be.last_read_s == read_s:
                    time.sleep(0.0002)
                time.sleep(max(0.0, be.last_read_s + 0.003 - time.monotonic()))
                last_sample_s = be.silence()
                assert wait_until(lambda: m.latch.active, 2.0)
                fault = m.latch.fault
                time.sleep(0.02)  # the safe stop follows the latch
                n_commands = be.commands_after_silence  # the holds until the trip, the safe stop
                time.sleep(0.1)
                assert n_commands >= 1 and be.commands_after_silence == n_commands  # latched: no command
                pauses = witness.paused_between(last_sample_s, fault.latched_at_s, min_s=trip_jitter_s - 0.001)
            finally:
                m.close()
            trip_age_s = fault.latched_at_s - last_sample_s
            print(f"attempt {attempt}: trip {trip_age_s * 1e3:.2f} ms after the last sample; "
                  f"pauses {[round((b - a) * 1e3, 1) for a, b in pauses]} ms")
            if not pauses:
                break
        else:
            pytest.fail("a pause of this machine in every attempt")
    assert fault.reason == "stale_state"
    assert STALE_STATE_MAX_AGE_S <= trip_age_s <= STALE_STATE_MAX_AGE_S + trip_jitter_s
    assert fault.details["age_s"] == pytest.approx(trip_age_s, abs=1e-3)
    assert fault.details["trigger"] == "deadline"


def test_a_fault_keeps_holding_and_release_needs_a_blend_backend(tmp_path):
    m = TrialManager(load_settings(runs_dir=tmp_path / "r", realtime=True, telemetry=False, rerun=False))
    m.start()
    try:
        c = TestClient(create_app(m))
        assert c.get("/state").json()["controller_state"] == "holding"  # sim backends engage by themselves
        r = c.post("/release")  # MuJoCo has no built-in controller to hand the arm to
        assert r.status_code == 409 and r.json()["error"] == "release_unsupported"
        assert c.post("/reach?wait=true", json=reachable_body(controller="minjerk")).json()["status"] == "succeeded"
        # a fault safe-stops and keeps the arm in a damped hold of the captured pose: never released
        assert c.post("/stop").status_code == 200
        t_end = time.monotonic() + 2
        while m.counters.get("fault_hold_ticks", 0) < 5 and time.monotonic() < t_end:
            time.sleep(0.01)
        held = m.counters.get("fault_hold_ticks", 0)
        time.sleep(0.2)
        assert m.counters.get("fault_hold_ticks", 0) > held + 5
        assert c.get("/state").json()["controller_state"] == "faulted"
        assert c.post("/engage").status_code == 409  # an operator resets first
        assert c.post("/reset").status_code == 200
        assert c.get("/state").json()["controller_state"] == "holding"
    finally:
        m.close()


def test_the_robot_starts_released_and_engages_only_when_asked(tmp_path):
    be = BlendBackend()
    m = TrialManager(load_settings(runs_dir=tmp_path / "runs", realtime=False, telemetry=False, rerun=False),
                     backend=be)  # auto_engage default: off on a blend backend (the robot)
    m.start()
    try:
        c = TestClient(create_app(m))
        assert c.get("/state").json()["controller_state"] == "released" and be.blends == [] and be.writes == 0
        r = c.post("/reach", json=reachable_body(controller="minjerk"))
        assert r.status_code == 409 and r.json()["error"] == "not_engaged" and be.blends == []
        assert c.post("/engage").status_code == 200
        rec = c.post("/reach?wait=true", json=reachable_body(controller="minjerk")).json()
        assert rec["status"] == "succeeded" and be.ramps() == ["in"]
    finally:
        m.close()
