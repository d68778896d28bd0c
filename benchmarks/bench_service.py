"""The service under load: tick compute and period jitter with telemetry on and off
(ratio printed), admission latency, while a load generator posts 50 requests/s.

Runs the real service (uvicorn on a free loopback port, MuJoCo backend, 100 Hz real
time) twice: telemetry off, then on (MCAP archive per trial; rerun off: no viewer).
The load generator posts dry-run reaches (full admission: validation, envelope, 30-restart
IK, min-jerk prediction) at 50 requests/s; trials are real reaches.
"""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run(telemetry: bool, trials: int = 4, rate_hz: float = 50.0) -> dict:
    import httpx
    import uvicorn

    from arm import load_arm_model
    from arm.kinematics import matrix_to_quat_wxyz
    from service.api import create_app
    from service.settings import load_settings
    from service.trials import TrialManager

    arm = load_arm_model()
    port = _free_port()
    with tempfile.TemporaryDirectory() as d:
        m = TrialManager(load_settings(runs_dir=d, realtime=True, telemetry=telemetry, rerun=False, port=port))
        m.start()
        server = uvicorn.Server(uvicorn.Config(create_app(m), host="127.0.0.1", port=port, log_level="warning"))
        th = threading.Thread(target=server.run, daemon=True)
        th.start()
        url = f"http://127.0.0.1:{port}"
        while not server.started:
            time.sleep(0.05)
        # the load generator is another process, like the harvesting stack
        gen = subprocess.Popen([sys.executable, __file__, "--load", url, str(rate_hz)], stdout=subprocess.PIPE)
        time.sleep(1.0)
        results = []
        with httpx.Client(timeout=30) as c:
            for k in range(trials):
                q = np.array([-1.4, 0.2, 0.0, 0.3, 0.0, 0.0, 0.0]) if k % 2 == 0 else np.zeros(7) + 0.05
                p, R = arm.fk(q)
                r = c.post(f"{url}/reach?wait=true", json={"position": p.tolist(),
                                                           "orientation": matrix_to_quat_wxyz(R).tolist()})
                rec = r.json()
                if rec.get("result"):
                    results.append(rec["result"])
        gen.send_signal(signal.SIGINT)
        load = json.loads(gen.communicate(timeout=30)[0].decode().strip().splitlines()[-1])
        server.should_exit = True
        th.join(timeout=5)
        m.close()
    comp = [r["compute_s"]["p99"] for r in results if r["compute_s"]["p99"] is not None]
    comp50 = [r["compute_s"]["p50"] for r in results if r["compute_s"]["p50"] is not None]
    late = [r["lateness_s"]["p99"] for r in results if r["lateness_s"]["p99"] is not None]
    a = np.array(load["latency_s"]) * 1e3
    codes = load["codes"]
    return {"telemetry": telemetry, "trials": len(results), "compute_p50_ms": 1e3 * float(np.median(comp50)),
            "compute_p99_ms": 1e3 * float(np.max(comp)), "jitter_p99_ms": 1e3 * float(np.max(late)),
            "admission_p50_ms": float(np.percentile(a, 50)), "admission_p99_ms": float(np.percentile(a, 99)),
            "requests": int(a.size), "codes": codes}


def load_generator(url: str, rate_hz: float) -> None:
    """Post dry-run reaches at ``rate_hz`` until SIGINT; print latencies as JSON."""
    import httpx

    from arm import load_arm_model
    from arm.kinematics import matrix_to_quat_wxyz

    arm = load_arm_model()
    rng = np.random.default_rng(0)
    lat, codes = [], {}
    try:
        with httpx.Client(timeout=10) as c:
            t_next = time.monotonic()
            while True:
                q = rng.uniform(arm.q_min_rad * 0.5, arm.q_max_rad * 0.5)
                p, R = arm.fk(q)
                body = {"position": p.tolist(), "orientation": matrix_to_quat_wxyz(R).tolist(), "dry_run": True}
                t = time.perf_counter()
                r = c.post(f"{url}/reach", json=body)
                lat.append(time.perf_counter() - t)
                codes[str(r.status_code)] = codes.get(str(r.status_code), 0) + 1
                t_next += 1.0 / rate_hz
                time.sleep(max(0.0, t_next - time.monotonic()))
    except KeyboardInterrupt:
        pass
    print(json.dumps({"latency_s": lat, "codes": codes}))


def main() -> None:
    # the load generator stops on SIGINT, which a job started in the background by a
    # non-interactive shell inherits ignored
    signal.signal(signal.SIGINT, signal.default_int_handler)
    if len(sys.argv) > 1 and sys.argv[1] == "--load":
        load_generator(sys.argv[2], float(sys.argv[3]))
        return
    off = run(False)
    on = run(True)
    print("# service under 50 req/s dry-run admission load, MuJoCo, 100 Hz real time")
    print(f"{'':28s}{'telemetry off':>16s}{'telemetry on':>16s}{'on/off':>10s}")
    for key, label in (("compute_p50_ms", "tick compute p50 [ms]"), ("compute_p99_ms", "tick compute p99 [ms]"),
                       ("jitter_p99_ms", "period jitter p99 [ms]"), ("admission_p50_ms", "admission p50 [ms]"),
                       ("admission_p99_ms", "admission p99 [ms]")):
        ratio = on[key] / off[key] if off[key] else float("nan")
        print(f"{label:28s}{off[key]:16.2f}{on[key]:16.2f}{ratio:10.2f}")
    print(f"requests: off {off['requests']} {off['codes']}, on {on['requests']} {on['codes']}; trials {off['trials']}/{on['trials']}")


if __name__ == "__main__":
    main()
