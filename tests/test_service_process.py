"""The service as a process: SIGKILL mid-trial, archive recovery, restart marks it interrupted."""

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from arm import load_arm_model
from arm.kinematics import matrix_to_quat_wxyz
from telemetry.recovery import recover_archive
from service.settings import load_settings
from tests.realtime_helpers import child_pids

REPO = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(cwd: Path, port: int) -> subprocess.Popen:
    env = {**os.environ, "G1REACH_RERUN": "false", "G1REACH_PORT": str(port), "PYTHONPATH": str(REPO)}
    return subprocess.Popen([sys.executable, "-m", "cli.main", "serve", "--backend", "mujoco"], cwd=cwd, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)


def _wait_for(url: str, proc: subprocess.Popen, path: str, what: str, timeout_s: float = 90.0) -> None:
    """Until ``GET path`` answers 200; raises if the service exits or ``timeout_s`` passes."""
    t_end = time.monotonic() + timeout_s
    last = "no answer"
    while time.monotonic() < t_end:
        if proc.poll() is not None:
            raise RuntimeError(f"service exited: {proc.stdout.read().decode()[-2000:]}")
        try:
            r = httpx.get(f"{url}{path}", timeout=1.0)
            if r.status_code == 200:
                return
            last = f"{r.status_code} {r.text[:1000]}"
        except httpx.HTTPError as exc:
            last = repr(exc)
        time.sleep(0.2)
    try:  # what the service says about itself, for the failure message
        state = httpx.get(f"{url}/state", timeout=1.0).text[:1500]
    except httpx.HTTPError as exc:
        state = repr(exc)
    raise TimeoutError(f"service did not {what} in {timeout_s} s; last {path}: {last}; /state: {state}")


def _wait_ready(url: str, proc: subprocess.Popen, timeout_s: float = 90.0) -> None:
    _wait_for(url, proc, "/ready", "become ready", timeout_s)


def _wait_up(url: str, proc: subprocess.Popen, timeout_s: float = 90.0) -> None:
    """Until the service answers /health (ready or not)."""
    _wait_for(url, proc, "/health", "come up", timeout_s)


def _reach_body() -> dict:
    p, R = load_arm_model().fk(np.array([-0.6, 0.4, 0.1, 0.8, 0.2, 0.1, 0.0]))
    return {"position": p.tolist(), "orientation": matrix_to_quat_wxyz(R).tolist()}


def _start_long_trial(url: str) -> str:
    """POST a reach that runs to its 8 s timeout (tiny tolerances); returns its id once running."""
    arm = load_arm_model()
    p, R = arm.fk(np.array([-1.4, 0.2, 0.0, 0.3, 0.0, 0.0, 0.0]))
    body = {"position": p.tolist(), "orientation": matrix_to_quat_wxyz(R).tolist(), "timeout_s": 8.0,
            "orientation_tolerance_rad": 1e-4, "position_tolerance_m": 1e-4}
    tid = httpx.post(f"{url}/reach", json=body, timeout=30).json()["trial_id"]
    t_end = time.monotonic() + 10
    while httpx.get(f"{url}/trials/{tid}").json()["status"] != "running" and time.monotonic() < t_end:
        time.sleep(0.02)
    return tid


def test_example_config_loads():
    s = load_settings(REPO / "deploy" / "g1reach.example.toml")
    assert s.backend == "zenoh" and s.kp_nm_per_rad == 50.0 and s.token is None


def test_sigkill_mid_trial_then_restart(tmp_path):
    port = _free_port()
    url = f"http://127.0.0.1:{port}"
    proc = _start(tmp_path, port)
    try:
        _wait_ready(url, proc)
        tid = _start_long_trial(url)
        t_running = time.monotonic()
        children = child_pids(proc.pid)
        time.sleep(3.0)
        proc.send_signal(signal.SIGKILL)
        elapsed_s = time.monotonic() - t_running
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert children and not _still_alive(children), "the admission worker outlived a killed service"
    archive = tmp_path / "runs" / "archives" / f"{tid}.mcap"
    assert archive.is_file()
    report = recover_archive(archive, tmp_path / "recovered.mcap")
    # telemetry runs in its own process (telemetry.process): orphaned by the kill, it
    # finishes the trial's archive itself, so the file is complete, not truncated
    assert report.messages > 0 and report.complete
    assert report.last_t_s >= elapsed_s - 1.0, (report.last_t_s, elapsed_s)  # at most 1 s lost

    proc2 = _start(tmp_path, port)
    try:
        _wait_up(url, proc2)
        rec = httpx.get(f"{url}/trials/{tid}").json()
        assert rec["status"] == "interrupted" and rec["reason"] == "process_restarted"
        # it died with the arm under its command: it starts faulted and moves nothing until a reset
        state = httpx.get(f"{url}/state").json()
        assert state["fault"] == "died_mid_trial", state
        assert httpx.get(f"{url}/ready").status_code == 503
        assert httpx.post(f"{url}/reach", json=_reach_body()).status_code == 409
        assert httpx.post(f"{url}/reset").status_code == 200
        _wait_ready(url, proc2)
    finally:
        proc2.send_signal(signal.SIGTERM)
        try:
            proc2.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc2.kill()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return Path(f"/proc/{pid}/stat").is_file() and Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"


def _still_alive(pids: list[int], timeout_s: float = 5.0) -> list[int]:
    """The processes of ``pids`` still alive after waiting up to ``timeout_s`` for them."""
    t_end = time.monotonic() + timeout_s
    while (alive := [p for p in pids if _alive(p)]) and time.monotonic() < t_end:
        time.sleep(0.05)
    return alive


def test_sigterm_mid_trial_shuts_down_gracefully(tmp_path):
    # systemctl stop: the running trial is cancelled and recorded, its archive finished,
    # and the admission worker process stopped (uvicorn re-raises SIGTERM after its own
    # shutdown, so this must happen in the app's shutdown, not after uvicorn.run).
    from service.store import TrialStore

    port = _free_port()
    url = f"http://127.0.0.1:{port}"
    proc = _start(tmp_path, port)
    try:
        _wait_ready(url, proc)
        children = child_pids(proc.pid)
        assert children, "the admission worker process"
        tid = _start_long_trial(url)
        time.sleep(0.5)
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert not _still_alive(children), "child processes outlived the service"
    store = TrialStore(tmp_path / "runs" / "trials.sqlite")
    try:
        rec = store.get(tid)
    finally:
        store.close()
    assert rec.status == "aborted" and rec.reason == "cancelled", (rec.status, rec.reason)
    assert rec.result["ticks"] > 10
    report = recover_archive(tmp_path / "runs" / "archives" / f"{tid}.mcap", tmp_path / "copy.mcap")
    assert report.complete and report.messages > 0  # finished (summary and footer), not cut off
