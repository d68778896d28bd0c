"""The service over real Zenoh sessions on loopback, as TWO PROCESSES (issue 6 acceptance).

``python -m cli.main sim`` (the MuJoCo robot emulator, unitree_hg over Zenoh) listens
on a free loopback port; ``python -m cli.main serve --backend zenoh`` connects to it
(``G1REACH_ZENOH_CONNECT``, a JSON list: pydantic-settings parses complex fields from
the environment as JSON) and serves HTTP on another free port. The tests drive the
service over HTTP only and observe the emulator through its counters, printed as JSON
lines every :data:`PRINT_EVERY_S` (``--print-every``).

The tests share one pair of processes (module fixture) and run in file order; the last
one kills the emulator. This machine (a 2-core VM) pauses processes for real: a bare
1 ms sleep loop on an otherwise idle machine sees a gap > 30 ms every ~2 s (max ~52 ms;
``benchmarks/bench_host_jitter.py``), which trips the (correct) 30 ms stale-state
watchdog of the service. Such a trip, while idle or in a trial before the kill, is
accepted only when the robot link's own count of 30 ms gaps in the state stream
(``late``, counted on arrival, independent of the watchdog) explains it, and the attempt
is then repeated; a trip after the kill is measured unless a pause witnessed by
:class:`tests.realtime_helpers.PauseWitness` overlaps it. At most :data:`STALL_RETRIES`
attempts; the emulator is killed soon after the trial starts to keep exposure short.
"""

from __future__ import annotations

import collections
import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from arm import load_arm_model
from arm.kinematics import matrix_to_quat_wxyz
from robot_link import hg_codec as hg  # zenoh is a core dependency: no skip when it is missing
from robot_link import transport as tr
from safety.guards import STALE_STATE_MAX_AGE_S
from tests.realtime_helpers import PauseWitness, raise_priority

REPO = Path(__file__).resolve().parents[1]
ARM = load_arm_model()
#: Start pose of the emulated arm [rad]: elbow bent, well inside every joint range.
Q0_RAD = (0.2, 0.3, 0.0, 0.8, 0.0, 0.0, 0.0)
#: Joint offset of the reachable target from the measured pose [rad] (~0.5 s of min-jerk).
REACH_OFFSET_RAD = np.array([-0.25, 0.15, 0.1, 0.2, 0.1, 0.1, 0.0])
#: Joint offset of the long trial's target [rad] (it never succeeds: tiny tolerances).
LONG_OFFSET_RAD = np.array([-0.4, 0.2, 0.1, 0.3, 0.1, 0.1, 0.0])
#: Emulator counter print period [s].
PRINT_EVERY_S = 0.2
#: Trip age allowed beyond the 30 ms limit in the service [s]. The trip must come from
#: the watchdog's deadline wake-up (its event says ``trigger: deadline``); how close to
#: 30 ms that wake-up comes is asserted in ``test_robot_link`` (the loop in the test's own
#: process, whose pauses the witness sees: 30.1-30.4 ms measured) and on simulated clocks
#: in ``test_loop``. Here the service is a third process that this VM or the CPU load can
#: starve on its own (a trip at 65 ms seen with no pause in the test process), so the
#: bound is one that only a pause explains (the service measured 30.1-30.4 ms otherwise).
TRIP_SLACK_S = 0.040
#: Window after the kill in which a witnessed pause that long spoils the measurement [s].
TRIP_WINDOW_S = STALE_STATE_MAX_AGE_S + TRIP_SLACK_S
#: Attempts of a trial before giving up (pauses, see the module docstring): about one
#: attempt in three is spoiled here, so 0.33**10 ~ 2e-5 is the chance to fail [-].
STALL_RETRIES = 10
#: Time the long trial runs before the emulator is killed [s] (short: less exposure).
KILL_AFTER_S = 0.2
#: Time for each process to start (imports, MuJoCo model, admission worker) [s].
START_TIMEOUT_S = 60.0


def _free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(REPO), "PYTHONUNBUFFERED": "1"}


def _stop_process(proc: subprocess.Popen, timeout_s: float = 15.0) -> None:
    """SIGTERM, then SIGKILL after ``timeout_s`` (only this test's own children)."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5.0)


class EmulatorProcess:
    """``python -m cli.main sim`` on ``endpoint``; a thread collects its counters."""

    def __init__(self, endpoint: str, cwd: Path, extra_args: tuple[str, ...] = ()) -> None:
        self.endpoint = endpoint
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "cli.main", "sim", "--zenoh-listen", endpoint, "--q0", *map(str, Q0_RAD),
             "--print-every", str(PRINT_EVERY_S), *extra_args],
            cwd=cwd, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1,
            preexec_fn=raise_priority)
        self._cond = threading.Condition()
        self.lines: list[str] = []
        self.stats: dict | None = None  # latest counters printed
        self.n_stats = 0  # counter lines seen
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            with self._cond:
                self.lines.append(line)
                if line.startswith("{"):
                    try:
                        self.stats = json.loads(line)
                        self.n_stats += 1
                    except json.JSONDecodeError:
                        pass
                self._cond.notify_all()
        with self._cond:
            self._cond.notify_all()

    def wait_stats(self, predicate, timeout_s: float) -> dict:
        """The first counters (printed after this call) that satisfy ``predicate``."""
        t_end = time.monotonic() + timeout_s
        with self._cond:
            seen = self.n_stats
            while True:
                if self.n_stats > seen and predicate(self.stats):
                    return dict(self.stats)
                seen = self.n_stats
                remaining = t_end - time.monotonic()
                if remaining <= 0 or self.proc.poll() is not None:
                    raise TimeoutError(f"emulator counters {self.stats} did not satisfy the condition; "
                                       f"output: {''.join(self.lines[-20:])}")
                self._cond.wait(min(remaining, 0.5))

    def kill(self) -> None:
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(timeout=10.0)

    def stop(self) -> None:
        _stop_process(self.proc, 10.0)


class CommandTap:
    """An independent Zenoh subscriber on the service's ``rt/arm_sdk`` stream: a session
    of this process listening on its own endpoint, to which the service also connects.
    Records the arrival time of every command (``time.monotonic()``, bounded)."""

    def __init__(self) -> None:
        self.endpoint = f"tcp/127.0.0.1:{_free_tcp_port()}"
        self.arrivals_s: collections.deque[float] = collections.deque(maxlen=200_000)
        self.payloads: collections.deque[tuple[float, bytes]] = collections.deque(maxlen=2_000)  # the latest
        self.session = tr.open_session(tr.LinkConfig(mode="peer", listen_endpoints=(self.endpoint,)))
        self.sub = self.session.declare_subscriber(hg.TOPIC_ARM_SDK, self._on_command)

    def _on_command(self, sample) -> None:
        t = time.monotonic()
        self.arrivals_s.append(t)
        self.payloads.append((t, sample.payload.to_bytes()))

    def between(self, t0_s: float, t1_s: float) -> np.ndarray:
        return np.array([t for t in list(self.arrivals_s) if t0_s <= t <= t1_s])

    def commands_since(self, t0_s: float) -> list[hg.LowCmd]:
        """The commands received since ``t0_s`` (of the latest 2000), decoded."""
        return [hg.decode_low_cmd(p) for t, p in list(self.payloads) if t >= t0_s]

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


class Stack:
    """The emulator and the service, both on free loopback ports, in ``cwd``, and a tap
    on the service's command stream."""

    def __init__(self, cwd: Path, emulator_args: tuple[str, ...] = ()) -> None:
        self.cwd = cwd
        self.endpoint = f"tcp/127.0.0.1:{_free_tcp_port()}"
        self.port = _free_tcp_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.seen = {"late": 0.0, "outages": 0.0}  # robot link counters when last explained
        self.emulators = [EmulatorProcess(self.endpoint, cwd, emulator_args)]
        self.emulator.wait_stats(lambda s: s["steps"] > 0, START_TIMEOUT_S)  # session open, stepping
        self.tap = CommandTap()
        # auto_engage: these tests exercise the link, not the operator's POST /engage
        env = {**_env(), "G1REACH_RERUN": "false",
               "G1REACH_ZENOH_CONNECT": json.dumps([self.endpoint, self.tap.endpoint]),
               "G1REACH_AUTO_ENGAGE": "true"}
        self.log_path = cwd / "service.log"
        self._log = self.log_path.open("wb")  # a file, not a pipe: uvicorn logs every request
        self.env = env
        self.service = self._serve(env)

    def _serve(self, env: dict[str, str]) -> subprocess.Popen:
        return subprocess.Popen(
            [sys.executable, "-m", "cli.main", "serve", "--backend", "zenoh", "--port", str(self.port)],
            cwd=self.cwd, env=env, stdout=self._log, stderr=subprocess.STDOUT, preexec_fn=raise_priority)

    def restart_service(self, **env: str) -> None:
        """A new service process in the same directory (its store, its weight file), with
        ``env`` on top of the stack's environment (after a kill)."""
        self.service = self._serve({**self.env, **env})

    @property
    def emulator(self) -> EmulatorProcess:
        return self.emulators[-1]

    def restart_emulator(self) -> EmulatorProcess:
        """A new emulator on the same port (after a kill)."""
        self.emulators.append(EmulatorProcess(self.endpoint, self.cwd))
        self.emulator.wait_stats(lambda s: s["steps"] > 0, START_TIMEOUT_S)
        return self.emulator

    def log_tail(self, n_chars: int = 3000) -> str:
        return self.log_path.read_text(errors="replace")[-n_chars:]

    def get(self, path: str, **kw) -> httpx.Response:
        return httpx.get(self.url + path, timeout=10.0, **kw)

    def post(self, path: str, **kw) -> httpx.Response:
        return httpx.post(self.url + path, **{"timeout": 30.0, **kw})

    def ready(self) -> httpx.Response | None:
        try:
            return self.get("/ready")
        except httpx.HTTPError:
            return None

    def wait_ready(self, timeout_s: float) -> None:
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            if self.service.poll() is not None:
                raise RuntimeError(f"service exited ({self.service.returncode}): {self.log_tail()}")
            r = self.ready()
            if r is not None and r.status_code == 200:
                return
            time.sleep(0.1)
        raise TimeoutError(f"service not ready within {timeout_s} s: {r.json() if r is not None else None}; "
                           f"{self.log_tail()}")

    def ensure_ready(self, timeout_s: float = 15.0) -> None:
        """Ready; a stale-state fault latched meanwhile (a real 30 ms trip when this VM
        paused a process) is reset first, after checking that the stream really had such
        a gap (:meth:`expect_stream_gap`); any other fault fails the test."""
        r = self.ready()
        if r is not None and r.status_code == 200:
            self._note_counters()
            return
        state = self.get("/state").json()
        if state["fault"] is not None:
            assert state["fault"] == "stale_state", f"unexpected fault: {state}"
            self.reset_after_gap("a fault latched while idle", "late", timeout_s)
        self.wait_ready(timeout_s)
        self._note_counters()

    def reset_after_gap(self, what: str, counter: str = "late", timeout_s: float = 15.0) -> None:
        """Check that a counted gap of the stream explains the latched fault
        (:meth:`expect_stream_gap`), then reset it once the state is fresh again."""
        self.expect_stream_gap(what, counter)
        self.wait_state_fresh(timeout_s)  # a reset on a stale link would trip again at once
        self.reset()
        self.wait_ready(timeout_s)
        self._note_counters()

    def _note_counters(self) -> None:
        m = self.metrics()
        self.seen = {k: m[k] for k in ("late", "outages")}

    def expect_stream_gap(self, what: str, counter: str = "late", timeout_s: float = 5.0) -> None:
        """A stale-state trip is only right when the state stream went quiet for 30 ms:
        the robot link counts each such gap on arrival (``late``; ``outages`` for gaps
        over 0.1 s), independently of the watchdog, so a trip that no counted gap
        explains is a false trip and fails the test."""
        t_end = time.monotonic() + timeout_s  # the gap is counted when the next sample arrives
        while (n := self.metrics()[counter]) <= self.seen[counter] and time.monotonic() < t_end:
            time.sleep(0.05)
        print(f"{what}: {counter} of the robot link {self.seen[counter]:.0f} -> {n:.0f}")
        assert n > self.seen[counter], f"{what}: a trip without a gap in the state stream ({counter}): a false trip"
        self._note_counters()

    def wait_state_fresh(self, timeout_s: float) -> None:
        """Until ``/ready`` reports a fresh state (also while a fault is latched)."""
        t_end = time.monotonic() + timeout_s
        while not ((r := self.ready()) is not None and r.json()["checks"]["state_fresh"]):
            if time.monotonic() > t_end:
                raise TimeoutError(f"no fresh state within {timeout_s} s: {r.json() if r is not None else None}")
            time.sleep(0.1)

    def reset(self) -> dict:
        r = self.post("/reset")
        assert r.status_code == 200, r.text
        return r.json()

    def wait_trial(self, trial_id: str, predicate, timeout_s: float) -> dict:
        t_end = time.monotonic() + timeout_s
        while True:
            rec = self.get(f"/trials/{trial_id}").json()
            if predicate(rec) or time.monotonic() > t_end:
                return rec
            time.sleep(0.05)  # gently: every request competes with the control thread for the GIL

    def metrics(self) -> dict[str, float]:
        """``g1reach_robot_link{counter=...}`` values of ``/metrics``."""
        text = self.get("/metrics").text
        return {m[1]: float(m[2]) for m in re.finditer(r'^g1reach_robot_link\{counter="(\w+)"\} (\S+)$', text, re.M)}

    def close(self) -> None:
        try:
            _stop_process(self.service, 20.0)  # close() ramps the arm out (1 s)
        finally:
            self._log.close()
            self.tap.close()
            for emu in self.emulators:
                emu.stop()


def _tripped_while_idle(r: httpx.Response) -> bool:
    """``POST /reach`` refused because a stale-state fault latched between the readiness
    check and the request (a stall while idle; the attempt is repeated)."""
    return r.status_code == 409 and r.json().get("fault") == "stale_state"


def _pause_outcome(rec: dict) -> str | None:
    """The robot link's counter that must explain an outcome this VM's pauses can cause:
    ``late`` for a stale-state trip (in the trial, or latched while it was queued); None
    for any other outcome (an outage no longer changes the arm_sdk weight)."""
    if rec["reason"] in ("stale_state", "fault_latched:stale_state"):
        return "late"
    return None


def _reach_body(q_rad: np.ndarray, **extra) -> dict:
    q = np.clip(q_rad, ARM.q_min_rad + 0.1, ARM.q_max_rad - 0.1)
    p, R = ARM.fk(q)
    return {"position": p.tolist(), "orientation": matrix_to_quat_wxyz(R).tolist(), "controller": "minjerk", **extra}


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    s = Stack(tmp_path_factory.mktemp("zenoh_service"))
    try:
        s.wait_state_fresh(START_TIMEOUT_S)  # up and streaming (imports, model, admission worker)
        s.ensure_ready(START_TIMEOUT_S)  # a first ramp-in stopped by a pause is explained, then reset
        yield s
    finally:
        s.close()


@pytest.mark.timeout(120)
def test_reachable_reach_succeeds_with_energy_and_archive(stack):
    for attempt in range(STALL_RETRIES):
        stack.ensure_ready()
        q = np.asarray(stack.get("/state").json()["q_rad"])
        if attempt == 0:  # the emulator's start pose, sagged a little (later: where a trial left it)
            np.testing.assert_allclose(q, Q0_RAD, atol=0.2)
        r = stack.post("/reach?wait=true", json=_reach_body(q + REACH_OFFSET_RAD), timeout=60.0)
        if _tripped_while_idle(r):
            print(f"attempt {attempt}: stale-state trip while idle")
            continue  # ensure_ready checks the stream's gap, resets and the trial is repeated
        assert r.status_code == 200, r.text
        rec = r.json()
        print(f"attempt {attempt}: {rec['status']}/{rec['reason']}")
        counter = _pause_outcome(rec)
        if counter is None:
            break
        # A pause of this VM tripped the 30 ms watchdog for real, in the trial or in the
        # idle hold just before it (the trial is then refused as "fault_latched:..."):
        # a trip the stream's own gaps do not explain fails here; else reset and repeat.
        stack.reset_after_gap(f"attempt {attempt}", counter)
    else:
        pytest.fail(f"stale-state trips in all {STALL_RETRIES} attempts")
    assert rec["status"] == "succeeded", (rec["reason"], rec["result"])
    assert rec["result"]["energy_j"] > 0 and rec["result"]["final_position_error_m"] < 0.04
    assert rec["result"]["ticks"] > 10
    t_end = time.monotonic() + 10.0  # the archive is finished by the telemetry thread
    while True:
        a = stack.get(f"/trials/{rec['id']}/archive")
        if (a.status_code == 200 and a.content.startswith(b"\x89MCAP")) or time.monotonic() > t_end:
            break
        time.sleep(0.1)
    assert a.status_code == 200 and a.content.startswith(b"\x89MCAP") and len(a.content) > 1000, a.status_code

    m = stack.metrics()  # the robot link's counters of the zenoh backend
    assert m["received"] > 500 and m["commands_sent"] >= rec["result"]["ticks"] and m["malformed"] == 0, m


#: Largest gap allowed in the service's command stream [s] (issue 11 acceptance: 50 ms, five
#: control periods; the stale-state budget of the robot side is 30 ms).
COMMAND_GAP_MAX_S = 0.050
#: A pause of this process at least this long overlapping a gap explains it [s]: the VM's
#: pauses stop every process (the gap is then the pause plus up to two periods).
GAP_PAUSE_MIN_S = COMMAND_GAP_MAX_S - 0.020


@pytest.mark.timeout(240)
def test_the_command_stream_never_pauses_around_reaches(stack):
    """Six reaches (out and back) and the idle time around them: the tap on rt/arm_sdk sees
    a command at least every 50 ms, trial ends and starts included, except where this VM
    paused (the witness tells those apart); a stale-state trip is explained and repeated."""
    with PauseWitness() as witness:
        for attempt in range(STALL_RETRIES):
            stack.ensure_ready()
            q0 = np.asarray(stack.get("/state").json()["q_rad"])
            t0 = time.monotonic()
            time.sleep(1.0)  # idle hold before
            outcomes = []
            for i in range(6):
                body = _reach_body(q0 + (REACH_OFFSET_RAD if i % 2 == 0 else 0.0))
                r = stack.post("/reach?wait=true", json=body, timeout=60.0)
                if _tripped_while_idle(r):
                    outcomes.append("late")
                    break
                assert r.status_code == 200, r.text
                rec = r.json()
                if _pause_outcome(rec) is not None:
                    outcomes.append(_pause_outcome(rec))
                    break
                assert rec["status"] == "succeeded", (rec["reason"], rec["result"])
                outcomes.append(None)
                time.sleep(0.3)  # idle hold between
            time.sleep(1.0)  # and after
            t1 = time.monotonic()
            if any(o is not None for o in outcomes):
                print(f"attempt {attempt}: a stale-state trip ({outcomes}); explained and repeated")
                stack.reset_after_gap(f"attempt {attempt}", "late")
                continue
            t = stack.tap.between(t0, t1)
            gaps = np.diff(t)
            big = [(float(t[i]), float(t[i + 1])) for i in np.flatnonzero(gaps > COMMAND_GAP_MAX_S)]
            unexplained = [(a, b) for a, b in big if not witness.paused_between(a, b, min_s=GAP_PAUSE_MIN_S)]
            rate_hz = len(t) / (t1 - t0)
            print(f"attempt {attempt}: {len(t)} commands in {t1 - t0:.1f} s ({rate_hz:.1f} Hz), "
                  f"max gap {gaps.max() * 1e3:.1f} ms, p99 {np.percentile(gaps, 99) * 1e3:.1f} ms, "
                  f"> 50 ms: {[round((b - a) * 1e3, 1) for a, b in big]} ms, unexplained "
                  f"{[round((b - a) * 1e3, 1) for a, b in unexplained]} ms")
            assert rate_hz > 90.0, "the service does not command the arm at 100 Hz"
            assert not unexplained, f"gaps in the command stream no pause explains: {unexplained}"
            break
        else:
            pytest.fail(f"stale-state trips in all {STALL_RETRIES} attempts")


@pytest.mark.timeout(60)
def test_bad_crc_lowcmd_is_dropped_and_counted_by_the_emulator(stack):
    stack.ensure_ready()
    before = stack.emulator.wait_stats(lambda s: True, 5.0)
    q_before = np.asarray(stack.get("/state").json()["q_rad"])
    session = tr.open_session(tr.LinkConfig(mode="peer", connect_endpoints=(stack.endpoint,)))
    try:
        pub = tr.BytesPublisher(session, hg.TOPIC_LOWCMD)
        # rt/lowcmd releases the built-in controller: this command would drive every joint
        # to 1 rad with stiff gains, were it accepted
        cmd = hg.left_arm_command(np.full(7, 1.0), np.zeros(7), np.zeros(7), np.full(7, 100.0), np.ones(7),
                                  motor_mode=1)
        good = hg.encode_low_cmd(cmd)
        bad = bytearray(good)
        bad[-4:] = (int.from_bytes(good[-4:], "little") ^ 0xDEADBEEF).to_bytes(4, "little")  # the CRC32
        stop = threading.Event()

        def publish() -> None:
            while not stop.is_set():
                pub.put(bytes(bad))
                stop.wait(0.05)

        publisher = threading.Thread(target=publish, daemon=True)
        publisher.start()
        try:
            after = stack.emulator.wait_stats(lambda s: s["bad_crc"] > before["bad_crc"], 10.0)
        finally:
            stop.set()
            publisher.join(5.0)
        pub.close()
    finally:
        session.close()
    assert after["bad_crc"] >= before["bad_crc"] + 1
    assert after["malformed"] == before["malformed"] and after["non_finite"] == before["non_finite"]
    q = np.asarray(stack.get("/state").json()["q_rad"])
    np.testing.assert_allclose(q, q_before, atol=0.05)  # the bad command did not drive the arm


@pytest.mark.timeout(150)
def test_emulator_sigkill_trips_stale_state_then_reset_recovers(stack):
    with PauseWitness() as witness:
        for attempt in range(STALL_RETRIES):
            stack.ensure_ready()
            q = np.asarray(stack.get("/state").json()["q_rad"])
            body = _reach_body(q + LONG_OFFSET_RAD, timeout_s=8.0, position_tolerance_m=1e-4,
                               orientation_tolerance_rad=1e-4)  # runs to its timeout unless stopped
            r = stack.post("/reach", json=body)
            if _tripped_while_idle(r):
                print(f"attempt {attempt}: stale-state trip while idle")
                continue  # ensure_ready checks the stream's gap, resets and repeats
            assert r.status_code == 202, r.text
            tid = r.json()["trial_id"]
            rec = stack.wait_trial(tid, lambda t: t["status"] != "queued", 10.0)
            assert rec["status"] in ("running", "aborted"), rec  # aborted: a stall tripped it (retried)
            time.sleep(KILL_AFTER_S)
            killed = stack.get(f"/trials/{tid}").json()["status"] == "running"
            if killed:
                stack.emulator.kill()
                t_kill = time.monotonic()
            rec = stack.wait_trial(tid, lambda t: t["status"] not in ("queued", "running"), 15.0)
            result = rec["result"] or {}
            events = result.get("safety_events") or [{}]
            trip_age_s = events[0].get("age_s", float("nan"))
            # the machine paused around the kill (this process sees the VM's pauses too)
            pauses = witness.paused_between(t_kill - 0.005, t_kill + TRIP_WINDOW_S, min_s=TRIP_SLACK_S - 0.005) \
                if killed else []
            print(f"attempt {attempt}: {rec['status']}/{rec['reason']}, trip age {trip_age_s * 1e3:.1f} ms, "
                  f"emulator killed: {killed}, pauses {[round((b - a) * 1e3, 1) for a, b in pauses]} ms")
            if killed:
                assert rec["reason"] == "stale_state", (rec["reason"], result)
                if not pauses:
                    break
                # a pause around the kill may have delayed a correct trip: measure again
                stack.restart_emulator()
                stack.wait_state_fresh(30.0)
                stack.reset()
                stack.wait_ready(15.0)
                stack._note_counters()
            else:
                # stopped before the kill: only right if a counted gap of the stream explains it
                counter = _pause_outcome(rec)
                assert counter is not None, (rec["reason"], result)
                stack.reset_after_gap(f"attempt {attempt}", counter)
        else:
            pytest.fail(f"starved in all {STALL_RETRIES} attempts: last trip age {trip_age_s * 1e3:.1f} ms")

    print(f"stale-state trip {trip_age_s * 1e3:.1f} ms after the last received sample "
          f"(limit {STALE_STATE_MAX_AGE_S * 1e3:.0f} ms)")
    assert rec["status"] == "aborted" and rec["reason"] == "stale_state"
    # the age counts from the backend's receive time of the last sample: the loop wakes
    # when it turns 30 ms old and trips there (not at the next 10 ms tick)
    assert STALE_STATE_MAX_AGE_S <= trip_age_s <= STALE_STATE_MAX_AGE_S + TRIP_SLACK_S
    assert events[0]["trigger"] == "deadline"  # the deadline wake-up, not a loop tick
    time.sleep(max(0.0, t_kill + 0.2 - time.monotonic()))  # older than /ready's 0.1 s freshness
    r = stack.ready()
    assert r.status_code == 503 and not r.json()["checks"]["no_fault"]
    assert not r.json()["checks"]["state_fresh"]  # the backend's own state age
    state = stack.get("/state").json()
    assert state["fault"] == "stale_state" and state["fault_details"]["age_s"] == pytest.approx(trip_age_s)

    emu = stack.restart_emulator()
    stack.wait_state_fresh(20.0)  # zenoh re-connects the peer (retry period ~1 s)
    latched = emu.wait_stats(lambda s: True, 5.0)
    assert latched["applied"] == 0  # latched: the worker does not command the robot
    assert stack.ready().status_code == 503

    cleared = stack.reset()
    assert cleared["cleared"]["reason"] == "stale_state"
    t_reset = time.monotonic()
    stack.wait_ready(5.0)
    print(f"/ready 200 {time.monotonic() - t_reset:.2f} s after POST /reset")
    # the controller ramps the arm_sdk weight in again (the restarted robot counts its tick
    # from 0: it holds no weight) and holds: 100 ramp commands (1 s at 100 Hz), then holds
    engaged = emu.wait_stats(lambda s: s["applied"] + s["replaced"] > 130, 10.0)
    assert engaged["bad_crc"] == engaged["malformed"] == engaged["non_finite"] == 0
    m = stack.metrics()
    assert m["outages"] >= 1 and m["received"] > 0, m


@pytest.mark.timeout(120)
def test_release_hands_the_arm_over_and_engage_takes_it_back(stack):
    """POST /release ramps arm_sdk out (the robot's own controller holds the arm) and
    nothing is admitted; POST /engage ramps it in again and reaches run."""
    for attempt in range(STALL_RETRIES):
        stack.ensure_ready()
        r = stack.post("/release")
        assert r.status_code == 200, r.text
        t_end = time.monotonic() + 10
        while stack.get("/state").json()["controller_state"] != "released" and time.monotonic() < t_end:
            time.sleep(0.05)
        state = stack.get("/state").json()
        if state["fault"] is not None:  # a pause of this VM tripped the link meanwhile: explained, repeated
            stack.reset_after_gap(f"attempt {attempt}", "late")
            stack.post("/engage")
            continue
        assert state["controller_state"] == "released"
        refused = stack.post("/reach", json=_reach_body(np.asarray(state["q_rad"]) + REACH_OFFSET_RAD))
        assert refused.status_code == 409 and refused.json()["error"] == "not_engaged"
        assert stack.post("/engage").status_code == 200
        t_end = time.monotonic() + 10
        while stack.get("/state").json()["controller_state"] != "holding" and time.monotonic() < t_end:
            time.sleep(0.05)
        assert stack.get("/state").json()["controller_state"] in ("holding", "faulted")
        if stack.get("/state").json()["fault"] is None:
            break
        stack.reset_after_gap(f"attempt {attempt} (engage)", "late")
    else:
        pytest.fail(f"starved in all {STALL_RETRIES} attempts")


#: Tokens of the restarted service in the SIGKILL test.
CLIENT_TOKEN, OPERATOR_TOKEN = "client-secret-0123456789", "operator-secret-0123456789"


@pytest.mark.timeout(240)
def test_zz_sigkill_mid_trial_restarts_faulted_and_sends_nothing_until_reset_and_engage(stack):
    """Issue 11 acceptance (the last test of the module: it replaces the service). SIGKILL
    in a trial; the restarted service (auto_engage off, tokens on) reports the fault, is
    not ready and sends no command until an operator resets and engages; the
    client token cannot reset. The robot kept the dead process's weight (1): the engage
    continues from it (no ramp from 0.01, a step to the built-in controller)."""
    stack.ensure_ready()
    q = np.asarray(stack.get("/state").json()["q_rad"])
    body = _reach_body(q + LONG_OFFSET_RAD, timeout_s=8.0, position_tolerance_m=1e-4,
                       orientation_tolerance_rad=1e-4)
    tid = stack.post("/reach", json=body).json()["trial_id"]
    stack.wait_trial(tid, lambda r: r["status"] != "queued", 10.0)
    time.sleep(0.3)
    stack.service.send_signal(signal.SIGKILL)
    stack.service.wait(10.0)
    t_kill = time.monotonic()
    stack.restart_service(G1REACH_AUTO_ENGAGE="false", G1REACH_TOKEN=CLIENT_TOKEN,
                          G1REACH_OPERATOR_TOKEN=OPERATOR_TOKEN)
    client = {"Authorization": f"Bearer {CLIENT_TOKEN}"}
    operator = {"Authorization": f"Bearer {OPERATOR_TOKEN}"}
    t_end = time.monotonic() + START_TIMEOUT_S
    while True:
        try:
            if stack.get("/health").status_code == 200:
                break
        except httpx.HTTPError:
            pass
        assert time.monotonic() < t_end and stack.service.poll() is None, stack.log_tail()
        time.sleep(0.2)
    stack.wait_state_fresh(20.0)
    time.sleep(1.0)
    state = stack.get("/state").json()
    assert state["fault"] == "died_mid_trial" and state["controller_state"] == "faulted", state
    assert stack.get(f"/trials/{tid}").json()["status"] == "interrupted"
    assert stack.ready().status_code == 503
    assert stack.post("/reset", headers=client).status_code == 403  # a client cannot clear the trip
    assert stack.post("/engage", headers=client).status_code == 403  # engaging is the operator's
    assert stack.post("/engage", headers=operator).status_code == 409  # nor engage while faulted
    assert len(stack.tap.between(t_kill + 0.1, time.monotonic())) == 0, "a restarted, faulted service commanded"

    assert stack.post("/reset", headers=operator).status_code == 200
    time.sleep(0.5)
    state = stack.get("/state").json()
    assert state["fault"] is None and state["controller_state"] == "released"
    assert state["arm_sdk_weight"] == 1.0  # what the robot still holds, from the dead process
    assert stack.ready().status_code == 503  # released: nothing would run
    assert len(stack.tap.between(t_kill + 0.1, time.monotonic())) == 0, "a reset alone commanded the arm"

    t_engage = time.monotonic()
    assert stack.post("/engage", headers=operator).status_code == 200
    stack.wait_ready(10.0)
    time.sleep(0.2)
    cmds = stack.tap.commands_since(t_engage)
    assert cmds, "no command after the engage"
    weights = [float(c.q_rad[hg.ARM_SDK_WEIGHT_INDEX]) for c in cmds]
    assert weights[0] == 1.0 and set(weights) == {1.0}, weights[:5]  # continued from the robot's weight
    q_held = np.asarray(cmds[0].q_rad)[list(hg.LEFT_ARM_MOTOR_INDICES)]
    q_now = np.asarray(stack.get("/state").json()["q_rad"])
    np.testing.assert_allclose(q_held, q_now, atol=0.05)  # it holds where the arm is
    r = stack.post("/reach?wait=true", json=_reach_body(q_now + REACH_OFFSET_RAD), headers=client, timeout=60.0)
    assert r.status_code == 200 and r.json()["status"] in ("succeeded", "aborted"), r.text
    if r.json()["status"] == "aborted":  # only a pause of this VM (a counted stream gap) may explain it
        assert _pause_outcome(r.json()) == "late", r.json()
