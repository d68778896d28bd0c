"""The installed wheel works as a user gets it: no source tree, no torch, no SB3.

Run by ``scripts/wheel_smoke.sh`` with the fresh venv's Python, from an empty working
directory: ``g1reach check``; ``g1reach serve`` (MuJoCo backend, telemetry and MCAP
archives on) to ``/ready``, one ``POST /reach?wait=true`` and its archive; SIGTERM; then
``g1reach eval --controller policy --episodes 5``. Exits non-zero with the failing step.
"""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx

#: Longest start-up of the service to /ready [s] (the admission worker imports Pinocchio
#: and the telemetry process starts: ~10 s on this 2-core VM).
READY_TIMEOUT_S = 120.0
#: Longest reach with ?wait=true [s] (3 s timeout + 3 s settle + the service's 30 s margin).
REACH_TIMEOUT_S = 60.0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _step(name: str, ok: bool, detail: str = "") -> None:
    print(f"wheel smoke: {'ok  ' if ok else 'FAIL'} {name}{': ' + detail if detail else ''}", flush=True)
    if not ok:
        raise SystemExit(1)


def main() -> int:
    bin_dir = Path(sys.executable).parent
    g1reach = str(bin_dir / "g1reach")
    import policy_runtime

    _step("installed, not the source tree", "site-packages" in policy_runtime.__file__, policy_runtime.__file__)
    for mod in ("torch", "stable_baselines3"):
        _step(f"{mod} not installed", importlib.util.find_spec(mod) is None)
    p = subprocess.run([g1reach, "check", "--json", "check.json"], capture_output=True, text=True, timeout=300)
    _step("g1reach check", p.returncode == 0, p.stdout.strip().splitlines()[-1] if p.returncode == 0 else p.stderr[-2000:])
    port = _free_port()
    env = {**os.environ, "G1REACH_PORT": str(port), "G1REACH_RERUN_GRPC_PORT": str(_free_port()),
           "G1REACH_RUNS_DIR": str(Path("runs").resolve())}
    log = open("serve.log", "w")
    srv = subprocess.Popen([g1reach, "serve"], env=env, stdout=log, stderr=subprocess.STDOUT)
    base = f"http://127.0.0.1:{port}"
    try:
        t0, ready = time.monotonic(), False
        while time.monotonic() - t0 < READY_TIMEOUT_S and srv.poll() is None:
            try:
                ready = httpx.get(f"{base}/ready", timeout=2.0).status_code == 200
            except httpx.HTTPError:
                ready = False
            if ready:
                break
            time.sleep(0.5)
        _step("g1reach serve reaches /ready", ready, f"{time.monotonic() - t0:.1f} s" if ready else Path("serve.log").read_text()[-3000:])
        r = httpx.post(f"{base}/reach", params={"wait": "true"}, timeout=REACH_TIMEOUT_S,
                       json={"position": [0.3, 0.25, 0.13], "orientation": [1.0, 0.0, 0.0, 0.0]})
        body = r.json()
        _step("POST /reach?wait=true succeeds", r.status_code == 200 and body.get("status") == "succeeded",
              f"{r.status_code} {json.dumps(body)[:300]}")
        tid = body.get("id") or body.get("trial_id")
        t0 = time.monotonic()
        while time.monotonic() - t0 < 10.0:
            a = httpx.get(f"{base}/trials/{tid}/archive", timeout=5.0)
            if a.status_code != 409:  # 409 archive_not_ready: still being closed
                break
            time.sleep(0.2)
        _step("GET /trials/{id}/archive is an MCAP file", a.status_code == 200 and a.content[:8] == b"\x89MCAP0\r\n",
              f"{a.status_code}, {len(a.content)} bytes")
    finally:
        srv.send_signal(signal.SIGTERM)
        try:
            rc = srv.wait(timeout=30)
        except subprocess.TimeoutExpired:
            srv.kill()
            rc = None
        log.close()
    _step("SIGTERM shuts the service down", rc is not None, f"exit {rc}")
    p = subprocess.run([g1reach, "eval", "--controller", "policy", "--episodes", "5", "--json", "eval.json"],
                       capture_output=True, text=True, timeout=600)
    _step("g1reach eval --controller policy --episodes 5", p.returncode == 0 and Path("eval.json").is_file(),
          p.stderr[-2000:] if p.returncode else f"success rate {json.loads(Path('eval.json').read_text())['success_rate']}")
    p = subprocess.run([g1reach, "train", "--out", "t"], capture_output=True, text=True, timeout=120)
    _step("g1reach train names the extra it needs", p.returncode == 2 and "g1reach[train]" in p.stderr, p.stderr.strip())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
