"""Telemetry in its own process (telemetry.process): the same archive as the
in-process hub, a ring that drops instead of blocking, a killed child, stamp ordering."""

from __future__ import annotations

import dataclasses
import logging
import os
import signal
import time
from multiprocessing import shared_memory
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from policy_runtime.energy import build_power_model
from policy_runtime.tick_record import TICK_DTYPE, new_rows
from robot_link.bms_codec import BatterySample
from robot_link.health import RobotHealth
from telemetry.archive import NS_PER_S
from telemetry.child import _Consumer
from telemetry.errors import TelemetryBackpressureError, TelemetryProcessDeadError, TelemetryProcessDied
from telemetry.hub import TelemetryHub
from telemetry.process import TelemetryProcess
from telemetry.ring import SHM_PREFIX, TickRing, cleanup_stale_segments, row_check
from tests.telemetry_helpers import DT_S, synthetic_meta, synthetic_record

N_TICKS = 200
CARD = {"name": "synthetic-policy", "weights_sha256": "ab" * 32}
#: Longest wait for the child to notice something in these tests [s] (a loaded 2-core CI box).
WAIT_S = 10.0
#: Bound on one sink call that must not wait for the child [s]: a blocking call would
#: hang for as long as the child is stopped; one preemption of this process on a shared
#: machine is ~10 ms.
SINK_MAX_S = 0.05


@pytest.fixture(scope="module")
def rows(arm):
    """N_TICKS synthetic ticks as TICK_DTYPE rows (what the loop hands to the sink)."""
    out = new_rows(N_TICKS)
    e = 0.0
    for k in range(N_TICKS):
        r = synthetic_record(arm, k, energy_j=e)
        e = r.energy_j
        out[k] = r.to_row()[0]
    return out.view(np.recarray)


def _health_sample(tick: int) -> dict:
    robot = RobotHealth(np.tile([40.0, 55.0], (7, 1)), np.array([0, 0, 0, 0x200, 0, 0, 0]), 5, np.zeros(3),
                        np.array([1.0, 0, 0, 0]))
    return {"tick": tick, "winding_c": np.full(7, 55.0), "casing_c": np.full(7, 40.0), "source": "measured",
            "model_winding_c": np.full(7, 54.0), "robot": robot,
            "battery": BatterySample(12.5, 50.4, 2.1, 90.0, 100.0)}


def _messages(path: Path) -> list[tuple]:
    with open(path, "rb") as f:
        return [(ch.topic, m.sequence, m.log_time, m.data) for _, ch, m in make_reader(f).iter_messages()]


def _metadata(path: Path) -> dict:
    with open(path, "rb") as f:
        return {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}


def _ticks(path: Path, topic: str = "/joint_state") -> list[int]:
    with open(path, "rb") as f:
        return [m.sequence for _, _, m in make_reader(f).iter_messages(topics=[topic])]


def _wait_until(cond, timeout_s: float = WAIT_S) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.01)
    return cond()


def _shm_exists(name: str) -> bool:
    try:
        shared_memory.SharedMemory(name=name).close()
    except FileNotFoundError:
        return False
    return True


# ---------------------------------------------------------------- (1) same archive
def test_archive_through_the_process_equals_the_hubs(arm, rows, tmp_path):
    """Rows, health samples, an event and the result through the process give the same
    MCAP messages (topic, tick, time, bytes) as through the in-process hub; the child
    computes the eq:power terms with the pickled power model as the hub does."""
    power = build_power_model(arm)
    meta = synthetic_meta("eq", tmp_path / "hub" / "eq.mcap", CARD)
    result = {"status": "aborted", "reason": "joint_velocity", "ticks": N_TICKS,
              "safety_events": [{"tick": 150, "reason": "joint_velocity", "value": 13.0}],
              "measured_energy": {"samples_t_v_a_soc": [[0.0, 50.4, 0.2, 90.0], [0.05, 50.4, 0.3, 90.0]]}}

    def feed(tel, m):
        tel.begin_trial(m)
        for r in rows:
            assert tel.sink(r)
            if r.tick % 10 == 0:
                assert tel.health(float(r.t_s), _health_sample(int(r.tick)))
            if r.tick == 120:
                assert tel.event("halfway", "info")
        tel.end_trial(result)
        return tel.close()

    hub_stats = feed(TelemetryHub(arm, power=power), meta)
    proc_meta = dataclasses.replace(meta, archive_path=tmp_path / "proc" / "eq.mcap")
    proc = TelemetryProcess(arm, power=power)
    name = proc.shm_name
    proc_stats = feed(proc, proc_meta)

    hub_msgs, proc_msgs = _messages(meta.archive_path), _messages(proc_meta.archive_path)
    topics = {t for t, *_ in hub_msgs}
    assert {"/joint_state", "/power", "/health", "/events", "/battery", "/result", "/tf"} <= topics
    assert [m[:3] for m in proc_msgs] == [m[:3] for m in hub_msgs]
    assert proc_msgs == hub_msgs  # byte for byte: same power terms, same encodings
    assert _ticks(proc_meta.archive_path) == list(range(N_TICKS))
    hub_meta, proc_meta_md = _metadata(meta.archive_path), _metadata(proc_meta.archive_path)
    for md in (hub_meta, proc_meta_md):
        md["trial"].pop("archive_path", None)
    assert proc_meta_md == hub_meta
    assert proc_stats.written_messages == hub_stats.written_messages == len(hub_msgs)
    assert proc_stats.queued_records == N_TICKS and proc_stats.dropped_records == 0
    assert proc_stats.write_errors == 0 and proc_stats.trials_finished == 1 and proc_stats.pending_items == 0
    assert proc.torn_rows == 0  # x86-64 (TSO) never shows a row before its bytes
    assert list(proc.errors) == [] and not _shm_exists(name)


# ---------------------------------------------------- (2) a full ring never blocks
def test_full_ring_drops_and_counts_without_waiting_for_a_stopped_child(arm, rows, tmp_path):
    cap, n_sinks = 64, 10_000
    tp = TelemetryProcess(arm, link_frames=False, ring_capacity=cap, control_queue_size=16)
    try:
        tp.begin_trial(synthetic_meta("full", tmp_path / "full.mcap"))
        assert tp.wait_idle(WAIT_S)  # the child has applied the begin (2 items: begin, barrier)
        os.kill(tp.child_pid, signal.SIGSTOP)
        try:
            call_s = np.empty(n_sinks)
            accepted = 0
            for k in range(n_sinks):
                r = rows[k % N_TICKS]
                t0 = time.perf_counter()
                ok = tp.sink(r)
                call_s[k] = time.perf_counter() - t0
                accepted += ok
            assert accepted == cap and tp.dropped_records == n_sinks - cap
            # a stopped child never answers: a waiting sink would hang here
            assert np.median(call_s) < 1e-3 and call_s.max() < SINK_MAX_S, (np.median(call_s), call_s.max())
            # the control queue is bounded too: events drop, end_trial refuses at once
            queued = sum(tp.event(f"e{i}", "info") for i in range(20))
            assert queued == 16
            t0 = time.perf_counter()
            with pytest.raises(TelemetryBackpressureError):
                tp.end_trial({"status": "succeeded"})
            assert time.perf_counter() - t0 < SINK_MAX_S
        finally:
            os.kill(tp.child_pid, signal.SIGCONT)
        assert _wait_until(lambda: tp.stats.pending_items == 0)
        tp.end_trial({"status": "succeeded", "reason": "success"})
        stats = tp.close()
    finally:
        tp.close()
    assert stats.queued_records == cap and stats.dropped_records == n_sinks - cap + 4
    assert stats.trials_finished == 1 and stats.write_errors == 0
    assert _ticks(tmp_path / "full.mcap") == [int(rows[k].tick) for k in range(cap)]


# ---------------------------------------------------------- (3) a killed child
def test_killed_child_sink_false_close_returns_memory_unlinked_restart_at_next_trial(arm, rows, tmp_path):
    records: list[logging.LogRecord] = []
    handler = logging.Handler()
    handler.emit = records.append
    logger = logging.getLogger("g1reach.telemetry")
    logger.addHandler(handler)
    tp = TelemetryProcess(arm, link_frames=False, restart_min_interval_s=0.0)
    name = tp.shm_name
    try:
        tp.begin_trial(synthetic_meta("a", tmp_path / "a.mcap"))
        assert all(tp.sink(r) for r in rows[:20]) and tp.wait_idle(WAIT_S)
        dead_pid = tp.child_pid
        os.kill(dead_pid, signal.SIGKILL)
        assert _wait_until(lambda: not tp.alive)
        call_s = []
        for r in rows[20:120]:
            t0 = time.perf_counter()
            assert tp.sink(r) is False
            call_s.append(time.perf_counter() - t0)
        assert max(call_s) < SINK_MAX_S and tp.dropped_records >= 100
        assert not tp.wait_idle(0.5)
        with pytest.raises(TelemetryProcessDeadError):
            tp.end_trial({"status": "succeeded"})
        died = [e for e in tp.errors if isinstance(e, TelemetryProcessDied)]
        assert len(died) == 1 and died[0].exitcode == -signal.SIGKILL and tp.stats.write_errors == 1
        assert [r.getMessage() for r in records].count("telemetry_process_died") == 1
        # the next trial restarts the child (on the supervisor thread) and is archived whole
        tp.begin_trial(synthetic_meta("b", tmp_path / "b.mcap"))
        assert all(tp.sink(r) for r in rows[:30])
        tp.end_trial({"status": "succeeded", "reason": "success"})
        assert tp.wait_idle(60.0) and tp.restarts == 1 and tp.child_pid != dead_pid
        # killed again, with no restart now: close still returns and cleans up
        tp._restart_enabled = False
        os.kill(tp.child_pid, signal.SIGKILL)
        assert _wait_until(lambda: not tp.alive)
        with pytest.raises(TelemetryProcessDeadError):
            tp.begin_trial(synthetic_meta("c", tmp_path / "c.mcap"))
        assert tp.sink(rows[0]) is False
        t0 = time.monotonic()
        stats = tp.close()
        assert time.monotonic() - t0 < 5.0
    finally:
        logger.removeHandler(handler)
        tp.close()
    assert not _shm_exists(name) and not Path("/dev/shm", name).exists()
    assert stats.trials_finished == 1  # b (a's child died before its end)
    assert _ticks(tmp_path / "b.mcap") == list(range(30))


# ------------------------------------------------------------- (4) ordering
def test_begin_end_events_and_health_land_with_their_ticks(arm, rows, tmp_path):
    """Items are applied after exactly the rows written before them: with the child
    running (items may reach it after the rows that follow them) and with the child
    stopped while everything is posted (it then sees every item and row at once)."""
    tp = TelemetryProcess(arm, link_frames=False)
    try:
        for stopped in (False, True):
            if stopped:
                os.kill(tp.child_pid, signal.SIGSTOP)
            try:
                a, b = (synthetic_meta(f"{n}{int(stopped)}", tmp_path / f"{n}{int(stopped)}.mcap") for n in "ab")
                tp.begin_trial(a)
                for r in rows[:40]:
                    tp.sink(r)
                    if r.tick == 19:
                        tp.event("after 19", "info")  # t_s None: the time of the last tick written
                    if r.tick == 29:
                        tp.health(float(r.t_s), _health_sample(29))
                tp.end_trial({"status": "succeeded", "reason": "success"})
                tp.begin_trial(b)
                for r in rows[:25]:
                    tp.sink(r)
                tp.end_trial({"status": "succeeded", "reason": "success"})
                done = tp.barrier()
            finally:
                if stopped:
                    os.kill(tp.child_pid, signal.SIGCONT)
            assert done.wait(WAIT_S)
            assert _ticks(a.archive_path) == list(range(40)) and _ticks(b.archive_path) == list(range(25))
            msgs = _messages(a.archive_path)
            ev = [m for m in msgs if m[0] == "/events" and b"after 19" in m[3]]
            assert len(ev) == 1 and ev[0][2] == a.start_time_ns + round(19 * DT_S * NS_PER_S)
            health = [m for m in msgs if m[0] == "/health"]
            assert len(health) == 1 and health[0][2] == a.start_time_ns + round(29 * DT_S * NS_PER_S)
            assert [m[0] for m in msgs][-1] == "/result"  # the end after the last tick
        stats = tp.close()
    finally:
        tp.close()
    assert stats.orphan_records == 0 and stats.trials_finished == 4 and stats.dropped_records == 0


# ---------------------------------------------------------- ring and clean-up units
class _StubHub:
    class stats:  # noqa: N801 - what _Consumer reads
        pending_items = 0

    def __init__(self) -> None:
        self.ticks: list[int] = []

    def sink(self, row) -> bool:
        self.ticks.append(int(row["tick"]))
        return True


def _write(ring: TickRing, k: int, tick: int, posted: int = 0) -> None:
    i = k % ring.capacity
    ring.rows[i] = new_rows(1)[0]
    ring.rows["tick"][i] = tick
    ring.check[i] = row_check(ring.slots[i], k) | posted << 32
    ring.hdr[8] = k + 1  # H_WRITE


def test_consumer_rereads_a_row_that_fails_its_check_and_waits_for_items_posted_before_a_row(monkeypatch):
    """What protects a weakly ordered (ARM) consumer: a row whose bytes do not match its
    check word is read again, then skipped after TORN_TIMEOUT_S; a row written after a
    control item the consumer has not received waits for it."""
    import telemetry.child as child_mod

    ring = TickRing.create(8)
    try:
        hub = _StubHub()
        c = _Consumer(ring, hub, None, None, os.getppid(), None, 1000)
        for k in range(3):
            _write(ring, k, 100 + k)
        ring.rows["t_s"][1] = 1.0  # row 1's bytes changed after its check word: stale/torn
        assert c._take(3) == 1 and hub.ticks == [100] and c.read == 1
        assert c._take(3) == 0 and c.torn == 0  # still within TORN_TIMEOUT_S: wait
        monkeypatch.setattr(child_mod, "TORN_TIMEOUT_S", 0.0)
        assert c._take(3) == 2 and hub.ticks == [100, 102] and c.torn == 1
        _write(ring, 3, 103, posted=1)  # an item was posted before row 3
        assert c._take(4) == 0 and c.read == 3  # not received yet
        c.received = 1
        assert c._take(4) == 1 and hub.ticks == [100, 102, 103]
        # the previous lap's row in a slot never verifies for this lap's index
        i = 11 % ring.capacity
        ring.rows["tick"][i] = 999
        ring.check[i] = row_check(ring.slots[i], 11 - ring.capacity)
        assert row_check(ring.slots[i], 11) != int(ring.check[i]) & 0xFFFF_FFFF
    finally:
        ring.release()
        ring.unlink()


def test_stale_segments_of_dead_pids_are_removed(tmp_path):
    import subprocess

    dead = subprocess.Popen(["true"])
    dead.wait()
    names = [f"{SHM_PREFIX}{dead.pid}_0", f"{SHM_PREFIX}{os.getpid()}_7", f"{SHM_PREFIX}1_0", "other_segment"]
    for n in names:
        (tmp_path / n).write_bytes(b"")
    removed = cleanup_stale_segments(tmp_path)
    assert removed == [names[0]]  # our own and pid 1's (alive) stay, foreign names are ignored
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(names[1:])


def _gone(pid: int) -> bool:
    """The process exited (a zombie nobody reaped counts: an orphan's reaper may be slow)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return True
    return state in ("Z", "X")


def test_a_killed_service_leaves_no_segment_and_its_child_closes_the_archive(tmp_path):
    """SIGKILL of the control process: its child notices (getppid), closes the open trial's
    archive (readable, without result) and unlinks the ring itself."""
    import subprocess
    import sys

    repo = Path(__file__).resolve().parents[1]
    archive = tmp_path / "killed.mcap"
    code = (f"import sys, time; sys.path.insert(0, {str(repo)!r})\n"
            "from pathlib import Path\n"
            "from telemetry.process import TelemetryProcess\n"
            "from tests.telemetry_helpers import synthetic_meta\n"
            "tp = TelemetryProcess(link_frames=False)\n"
            f"tp.begin_trial(synthetic_meta('killed', Path({str(archive)!r})))\n"
            "assert tp.wait_idle(10.0)\n"
            "print(tp.shm_name, tp.child_pid, flush=True)\n"
            "time.sleep(60)\n")
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, cwd=repo)
    try:
        name, child_pid = proc.stdout.readline().split()
        assert _shm_exists(name)
        proc.kill()
        proc.wait(WAIT_S)
        assert _wait_until(lambda: _gone(int(child_pid)))
    finally:
        if proc.poll() is None:
            proc.kill()
    # whoever unlinks it (the child on its way out, or the killed parent's resource tracker,
    # which notices the death through its pipe) does so asynchronously: within WAIT_S
    assert _wait_until(lambda: not _shm_exists(name))
    with open(archive, "rb") as f:
        assert make_reader(f).get_summary() is not None  # closed properly, not truncated


def test_a_child_that_cannot_start_raises_and_leaves_no_segment(tmp_path):
    from telemetry.errors import TelemetryStartError

    def ours() -> set[str]:
        return {p.name for p in Path("/dev/shm").glob(f"{SHM_PREFIX}{os.getpid()}_*")}

    before = ours()
    with pytest.raises(TelemetryStartError) as info:
        TelemetryProcess(model_path=tmp_path / "missing.xml")
    assert "ArmModelError" in info.value.reason and info.value.exitcode == 1
    assert ours() == before


def test_metrics_show_the_telemetry_process(tmp_path):
    """/metrics says whether the telemetry process runs, and how often it was restarted."""
    from fastapi.testclient import TestClient

    from service.api import create_app
    from service.settings import load_settings
    from service.trials import TrialManager

    m = TrialManager(load_settings(runs_dir=tmp_path / "runs", realtime=False, telemetry=True, rerun=False))
    m.start()
    try:
        text = TestClient(create_app(m)).get("/metrics").text
        assert "g1reach_telemetry_process_alive 1.0" in text
        assert "g1reach_telemetry_process_restarts_total 0.0" in text
    finally:
        m.close()
