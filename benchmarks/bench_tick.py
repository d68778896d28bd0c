"""The 100 Hz tick in the live service against its floor, in one run (issue 14).

Three runs on the MuJoCo backend at 100 Hz real time, side by side:

- ``floor``: the bare loop on the same backend: read, observation, actor (the service's
  numpy actor), action mapping, the torque clamp, write; nothing else.
- ``service``: the service as ``make serve`` runs it (settings defaults: telemetry and rerun
  on, gc paused in reaches), uvicorn serving HTTP in the same process, and another process
  posting 50 dry-run admissions per second; ``--reaches`` real reaches through ``POST /reach``.
- ``service, telemetry off``: the same with ``telemetry = false`` (no MCAP, no rerun).

- ``mujoco_substeps``: only the C part every tick above contains, the backend's
  ``n_substeps`` bare ``mj_step`` calls per 10 ms period: a lower bound of the floor on this
  machine (what no Python-side work can remove).

Per tick: compute = wake-up -> command written (backend step included), the number every
trial record reports. A separate process (``--witness``) sleeps 1 ms at a time and records
when it was not run for more than :data:`PAUSE_MIN_S`: ticks overlapping such a pause are
the VM's pauses, counted apart ("outside pauses" is what the acceptance compares).

Output: a table, the ratios service / floor (p50) and telemetry on / off (p50), and
``results/tick_floor/<date>.json``.

    .venv/bin/python benchmarks/bench_tick.py [--reaches 8] [--floor-ticks 1500]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if not os.environ.get("PYTHONPATH"):
    sys.path.insert(0, str(REPO))  # else the code under test comes from PYTHONPATH (an older checkout)

#: A gap of the witness process longer than this is a pause of the VM [s] (the witness
#: sleeps 1 ms; this VM's scheduler gaps under load stay below 2 ms, bench_host_jitter.py).
PAUSE_MIN_S = 0.004
#: The witness's sleep [s].
WITNESS_PERIOD_S = 0.001
#: Admission load from the other process [requests/s] (issue 14).
LOAD_RATE_HZ = 50.0
#: Reach goals, alternated [rad]: the arm raised forward and a bent-elbow pose in front.
GOALS_RAD = (np.array([-0.8, 0.3, 0.0, 0.45, 0.0, 0.0, 0.0]), np.array([-0.4, 0.2, 0.1, 0.9, 0.1, 0.0, 0.0]))


# ----------------------------------------------------------------- the pause witness
def witness_main() -> None:
    """Child process: record pauses until SIGINT, print them as JSON [(start_s, end_s)]."""
    pauses = []
    last = time.monotonic()
    try:
        while True:
            time.sleep(WITNESS_PERIOD_S)
            now = time.monotonic()
            if now - last > PAUSE_MIN_S:
                pauses.append((last, now))
            last = now
    except KeyboardInterrupt:
        pass
    print(json.dumps(pauses), flush=True)


class Witness:
    def __enter__(self) -> "Witness":
        self.proc = subprocess.Popen([sys.executable, __file__, "--witness"], stdout=subprocess.PIPE)
        time.sleep(0.5)
        return self

    def __exit__(self, *exc) -> None:
        self.proc.send_signal(signal.SIGINT)
        self.pauses = [tuple(p) for p in json.loads(self.proc.communicate(timeout=30)[0].decode().strip() or "[]")]


def split_by_pauses(t_wake_s: np.ndarray, compute_s: np.ndarray, pauses) -> tuple[np.ndarray, int]:
    """Compute times of the ticks outside every pause, and how many ticks overlapped one."""
    inside = np.zeros(len(t_wake_s), dtype=bool)
    t_end = t_wake_s + compute_s
    for a, b in pauses:
        inside |= (t_wake_s < b) & (t_end > a)
    return compute_s[~inside], int(inside.sum())


def stats_ms(x_s: np.ndarray) -> dict:
    x = np.asarray(x_s) * 1e3
    if not x.size:
        return {"n": 0, "p50": float("nan"), "p99": float("nan"), "max": float("nan")}
    return {"n": int(x.size), "p50": float(np.percentile(x, 50)), "p99": float(np.percentile(x, 99)),
            "max": float(x.max())}


# ----------------------------------------------------------------- the floor
def run_floor(n_ticks: int) -> tuple[np.ndarray, np.ndarray]:
    """The bare loop on MuJoCo: (wake times [s], compute times [s]) of ``n_ticks`` ticks."""
    from arm import load_arm_model
    from arm.ik import solve_ik
    from policy_runtime.actor import load_actor
    from policy_runtime.loop import LoopConfig
    from policy_runtime.action import attractor_reference_step
    from policy_runtime.observation import observation_single
    from arm.kinematics import orientation_error
    from safety.pipeline import SafetyPipeline
    from sim_backend.mujoco_backend import MujocoBackend

    arm = load_arm_model()
    actor = load_actor(arm=arm)
    be = MujocoBackend()
    safety = SafetyPipeline.for_arm(arm, proximity=False, health=False)
    cfg = LoopConfig()
    kp, kd = np.full(7, cfg.kp_nm_per_rad), np.full(7, cfg.kd_nm_s_per_rad)
    t_wake, compute = np.zeros(n_ticks), np.zeros(n_ticks)
    k, goal = 0, 0
    while k < n_ticks:
        q0 = be.read_state().q_rad
        q_goal = GOALS_RAD[goal % 2]
        goal += 1
        p_t, R_t = arm.fk(q_goal)
        q_ik = solve_ik(arm, p_t, R_t, q_init_rad=q0).q_rad
        q_ref, dq_ref = q0.copy(), np.zeros(7)
        deadline = time.monotonic()
        for step in range(300):
            if k >= n_ticks:
                break
            deadline += cfg.dt_s
            remaining = deadline - time.monotonic()
            if remaining > 0:
                time.sleep(remaining)
            t0 = time.monotonic()
            s = be.read_state()                                                  # read
            p, R = arm.fk(s.q_rad)
            obs = observation_single(actor.obs_spec, s.q_rad, s.dq_rad_s, p, p_t, orientation_error(R_t, R),
                                     min(step, actor.obs_spec.horizon_steps), q_ik)
            a = actor.act1(obs)                                                  # actor
            q_ref, dq_ref = attractor_reference_step(actor.act_spec, q_ref, dq_ref, q_ik, a)
            shaped = safety.shape_command(s.q_rad, s.dq_rad_s, q_ref, dq_ref, kp, kd,  # clamp
                                          arm.gravity_torque(s.q_rad))
            be.write_command(shaped.command)                                     # write
            t_wake[k], compute[k] = t0, time.monotonic() - t0
            k += 1
    be.close()
    return t_wake, compute


def run_substeps(n_ticks: int) -> tuple[np.ndarray, np.ndarray]:
    """The backend's bare substeps at 100 Hz real time: (wake times [s], compute times [s])
    of ``n_ticks`` periods of ``n_substeps`` ``mj_step`` calls, nothing else."""
    import mujoco

    from sim_backend.mujoco_backend import MujocoBackend

    be = MujocoBackend()
    m, d, n = be.model, be.data, be.n_substeps
    t_wake, compute = np.zeros(n_ticks), np.zeros(n_ticks)
    deadline = time.monotonic()
    for k in range(n_ticks):
        deadline += 0.01
        remaining = deadline - time.monotonic()
        if remaining > 0:
            time.sleep(remaining)
        t0 = time.monotonic()
        for _ in range(n):
            mujoco.mj_step(m, d)
        t_wake[k], compute[k] = t0, time.monotonic() - t0
    be.close()
    return t_wake, compute


# ----------------------------------------------------------------- the service
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_service(reaches: int, telemetry: bool) -> tuple[np.ndarray, np.ndarray, dict]:
    """The live service with its defaults (``telemetry`` and rerun on or both off), 50 req/s
    of dry-run admissions from another process: per reach tick (wake [s], compute [s])."""
    import httpx
    import uvicorn

    from arm import load_arm_model
    from arm.kinematics import matrix_to_quat_wxyz
    from service.api import create_app
    from service.settings import load_settings
    from service.trials import TrialManager

    arm = load_arm_model()
    port = _free_port()
    walls, comps, outcomes = [], [], []
    with tempfile.TemporaryDirectory() as d:
        overrides = {} if telemetry else {"telemetry": False, "rerun": False}
        m = TrialManager(load_settings(runs_dir=d, port=port, rerun_grpc_port=_free_port(), **overrides))
        original_end = m._on_reach_end

        def on_reach_end(reach, run):  # control thread: the run's own per-tick numbers, copied
            if hasattr(run, "trace"):
                lateness, compute = run.trace["lateness_s"][:run.k].copy(), run.trace["compute_s"][:run.k].copy()
            else:  # the code before issue 14 (per-tick lists), for the before/after comparison
                lateness, compute = np.asarray(run.rec["lateness"]), np.asarray(run.rec["compute"])
            n = len(compute)
            walls.append(run.t0_s + np.arange(n) * run.dt_s + lateness)  # wake = deadline + lateness
            comps.append(compute)
            original_end(reach, run)

        m.controller.on_reach_end = on_reach_end
        m.start()
        server = uvicorn.Server(uvicorn.Config(create_app(m), host="127.0.0.1", port=port, log_level="warning"))
        th = threading.Thread(target=server.run, daemon=True)
        th.start()
        while not server.started:
            time.sleep(0.05)
        url = f"http://127.0.0.1:{port}"
        gen = subprocess.Popen([sys.executable, __file__, "--load", url, str(LOAD_RATE_HZ)], stdout=subprocess.PIPE)
        time.sleep(1.0)
        with httpx.Client(timeout=60) as c:
            for k in range(reaches):
                p, R = arm.fk(GOALS_RAD[k % 2])
                r = c.post(f"{url}/reach?wait=true", json={"position": p.tolist(),
                                                           "orientation": matrix_to_quat_wxyz(R).tolist()})
                body = r.json()
                outcomes.append(body.get("status", body.get("error")))
                if m.latch.active:  # e.g. a stale_state trip from a pause of this VM
                    m.reset("bench")
        gen.send_signal(signal.SIGINT)
        load = json.loads(gen.communicate(timeout=30)[0].decode().strip().splitlines()[-1])
        server.should_exit = True
        th.join(timeout=5)
        m.close()
    info = {"outcomes": outcomes, "admissions": sum(load["codes"].values()), "admission_codes": load["codes"]}
    if not walls:
        return np.zeros(0), np.zeros(0), info
    return np.concatenate(walls), np.concatenate(comps), info


def load_generator(url: str, rate_hz: float) -> None:
    """Child process: dry-run reaches at ``rate_hz`` until SIGINT; prints status counts."""
    import httpx

    from arm import load_arm_model
    from arm.kinematics import matrix_to_quat_wxyz

    arm = load_arm_model()
    rng = np.random.default_rng(0)
    codes: dict[str, int] = {}
    try:
        with httpx.Client(timeout=10) as c:
            t_next = time.monotonic()
            while True:
                p, R = arm.fk(GOALS_RAD[0] + rng.uniform(-0.2, 0.2, 7))
                r = c.post(f"{url}/reach", json={"position": p.tolist(), "orientation": matrix_to_quat_wxyz(R).tolist(),
                                                 "dry_run": True})
                codes[str(r.status_code)] = codes.get(str(r.status_code), 0) + 1
                t_next += 1.0 / rate_hz
                time.sleep(max(0.0, t_next - time.monotonic()))
    except KeyboardInterrupt:
        pass
    print(json.dumps({"codes": codes}), flush=True)


def _code_version() -> str:
    """The git commit of the code under test (the service's modules, which may come from
    another checkout via PYTHONPATH)."""
    import service

    root = Path(service.__file__).resolve().parents[1]
    try:
        return subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, timeout=10).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    # the children stop on SIGINT; a job started in the background by a non-interactive
    # shell inherits SIGINT ignored (found: the witness never stopped, bench hung)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    if argv[:1] == ["--witness"]:
        witness_main()
        return 0
    if argv[:1] == ["--load"]:
        load_generator(argv[1], float(argv[2]))
        return 0
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reaches", type=int, default=8)
    ap.add_argument("--floor-ticks", type=int, default=1500)
    ap.add_argument("--out", type=Path, default=REPO / "results" / "tick_floor")
    ap.add_argument("--only", nargs="+", choices=("mujoco_substeps", "floor", "service", "service_telemetry_off"),
                    help="run only these (e.g. the service runs on an older checkout: PYTHONPATH=that checkout)")
    args = ap.parse_args(argv)
    runs = {}
    for name, fn in (("mujoco_substeps", lambda: run_substeps(args.floor_ticks) + ({},)),
                     ("floor", lambda: run_floor(args.floor_ticks) + ({},)),
                     ("service", lambda: run_service(args.reaches, True)),
                     ("service_telemetry_off", lambda: run_service(args.reaches, False))):
        if args.only and name not in args.only:
            continue
        print(f"running {name} ...", flush=True)
        with Witness() as w:
            t_wake, comp, info = fn()
        outside, n_paused = split_by_pauses(t_wake, comp, w.pauses)
        runs[name] = {"outside_pauses_ms": stats_ms(outside), "all_ms": stats_ms(comp), "ticks_in_pauses": n_paused,
                      "pauses": len(w.pauses), **info}
    nan = {"p50": float("nan"), "p99": float("nan")}
    f, s, off = (runs[k]["outside_pauses_ms"] if k in runs else nan for k in ("floor", "service", "service_telemetry_off"))
    sub = runs["mujoco_substeps"]["outside_pauses_ms"] if "mujoco_substeps" in runs else nan
    summary = {"service_over_floor_p50": s["p50"] / f["p50"], "mujoco_substeps_p50_ms": sub["p50"], "telemetry_on_over_off_p50": s["p50"] / off["p50"],
               "cpus": os.cpu_count(), "load_average_1min": os.getloadavg()[0], "code": _code_version(),
               "acceptance": {"service_p50_le_0.3ms": s["p50"] <= 0.3, "service_p99_le_1ms": s["p99"] <= 1.0,
                              "service_over_floor_le_2": s["p50"] / f["p50"] <= 2.0,
                              "telemetry_ratio_le_1.1": s["p50"] / off["p50"] <= 1.1}}
    print("\n# tick compute (wake -> command written) [ms], MuJoCo, 100 Hz real time, outside VM pauses")
    print(f"{'run':26s}{'ticks':>8s}{'p50':>9s}{'p99':>9s}{'max':>9s}{'in pauses':>11s}")
    for name, r in runs.items():
        o = r["outside_pauses_ms"]
        print(f"{name:26s}{o['n']:8d}{o['p50']:9.3f}{o['p99']:9.3f}{o['max']:9.3f}{r['ticks_in_pauses']:11d}")
    print(f"service / floor p50: {summary['service_over_floor_p50']:.2f}   "
          f"telemetry on / off p50: {summary['telemetry_on_over_off_p50']:.2f}")
    print(json.dumps(summary["acceptance"]))
    args.out.mkdir(parents=True, exist_ok=True)
    out = args.out / f"{time.strftime('%Y%m%d-%H%M%S')}.json"
    out.write_text(json.dumps({"runs": runs, "summary": summary}, indent=2))
    print(f"written {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
