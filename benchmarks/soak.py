"""A day in the orchard, shortened: continuous reaches against ``g1reach serve`` (issue 16).

Starts ``g1reach serve`` with its defaults (MuJoCo backend, telemetry and rerun on, no
viewer connected) in ``OUT/service/`` (or uses ``--url``), then sends one reach after
another through ``POST /reach?wait=true`` to random reachable poses (the reachable
apple-picking envelope of ``training.robustness.reachable_targets``), and samples:

* the RSS of every process of the service (the service and its children: the admission
  worker; the rerun server lives in the service process) [MB], from ``/proc``;
* disk: the archive directory and the SQLite store [MB], free space [MB];
* each trial's outcome, its tick lateness and compute p99 / max [ms], its energy, its
  archive (path, or pruned);
* pauses of this machine (a :class:`tests.realtime_helpers.PauseWitness` in this process):
  a trial during which the whole VM paused is flagged, not hidden.

Everything is appended to ``OUT/trials.csv`` and ``OUT/samples.csv`` as it happens (an
interrupted run keeps its data; ``--analyse OUT`` redoes the summary and the plot from the
CSVs). At the end: growth per hour of each quantity after the warm-up, the acceptance
checks of issue 16, ``OUT/summary.json`` and ``OUT/soak.png``.

    .venv/bin/python benchmarks/soak.py --minutes 60 --out results/soak/60min
    .venv/bin/python benchmarks/soak.py --minutes 10 --env G1REACH_ARCHIVE_MAX_MB=200
    .venv/bin/python benchmarks/soak.py --analyse results/soak/60min
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tests.realtime_helpers import child_pids  # noqa: E402

#: RSS sampling period [s].
SAMPLE_EVERY_S = 10.0
#: Warm-up excluded from the growth figures [min] (issue 16 acceptance: 5 minutes).
WARMUP_MIN = 5.0
#: Acceptance (issue 16): total RSS growth after the warm-up [MB] over 60 minutes.
RSS_GROWTH_MAX_MB = 50.0
#: Acceptance: median lateness p99 of the last 100 trials vs trials 100-200 [-], and its bound [ms].
LATENESS_RATIO_MAX = 1.2
LATENESS_P99_MAX_MS = 20.0
#: A trial during which this process saw a pause this long is flagged ``paused`` [s]
#: (the VM's pauses stop every process; benchmarks/bench_host_jitter.py).
PAUSE_FLAG_S = 0.010
#: Number of distinct targets cycled through [-], and their seed.
TARGETS = 200
SEED = 16

TRIAL_FIELDS = ("i", "t_s", "trial_id", "status", "reason", "duration_s", "settled_s", "lateness_p99_ms",
                "lateness_max_ms", "compute_p99_ms", "compute_max_ms", "energy_j", "final_position_error_m",
                "archive", "paused_ms", "http_s")
SAMPLE_FIELDS = ("t_s", "reaches", "pid", "name", "rss_mb", "archives_mb", "store_mb", "free_mb")


# ------------------------------------------------------------------ processes
def process_tree(pid: int) -> list[int]:
    """``pid`` and all its descendants."""
    todo, seen = [pid], []
    while todo:
        p = todo.pop()
        seen.append(p)
        todo.extend(child_pids(p))
    return seen


def rss_mb(pid: int) -> float:
    """Resident set size of ``pid`` [MB] (``VmRSS``), nan when gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return math.nan


def process_name(pid: int) -> str:
    try:
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return "?"
    text = " ".join(c.decode(errors="replace") for c in cmd if c)
    if "resource_tracker" in text:
        return "resource_tracker"
    if "multiprocessing" in text or "spawn_main" in text:
        return "admission_worker"
    if "serve" in text:
        return "service"
    return Path(cmd[0].decode(errors="replace")).name if cmd and cmd[0] else "?"


def dir_mb(path: Path) -> float:
    """Total size of the files under ``path`` [MB = 1e6 bytes] (0 when missing)."""
    from service.retention import directory_size_bytes

    return directory_size_bytes(path) / 1e6 if path.is_dir() else 0.0


# ------------------------------------------------------------------ the run
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_service(out: Path, port: int, plant: str | None, env_extra: dict[str, str]) -> subprocess.Popen:
    work = out / "service"
    work.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "G1REACH_PORT": str(port), "PYTHONPATH": str(REPO), **env_extra}
    cmd = [str(REPO / ".venv" / "bin" / "g1reach"), "serve"]
    if not Path(cmd[0]).exists():
        cmd = [sys.executable, "-m", "cli.main", "serve"]
    if plant:
        cmd += ["--plant", str(Path(plant).resolve())]
    log = (out / "service.log").open("ab")
    return subprocess.Popen(cmd, cwd=work, env=env, stdout=log, stderr=subprocess.STDOUT)


def wait_ready(url: str, proc: subprocess.Popen | None, timeout_s: float = 180.0) -> None:
    import httpx

    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"the service exited with {proc.returncode}")
        try:
            if httpx.get(f"{url}/ready", timeout=2.0).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.5)
    raise TimeoutError("the service did not become ready")


def target_bodies(n: int, seed: int) -> list[dict]:
    from arm.kinematics import matrix_to_quat_wxyz
    from training.robustness import reachable_targets

    t = reachable_targets(n, seed)
    return [{"position": t.p_target_m[i].tolist(), "orientation": matrix_to_quat_wxyz(t.R_target[i]).tolist()}
            for i in range(n)]


def run(args: argparse.Namespace) -> Path:
    import httpx

    from tests.realtime_helpers import PauseWitness

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    env_extra = dict(kv.split("=", 1) for kv in args.env)
    proc = None
    if args.url:
        url, runs = args.url.rstrip("/"), Path(args.runs_dir) if args.runs_dir else None
    else:
        port = _free_port()
        url = f"http://127.0.0.1:{port}"
        proc = start_service(out, port, args.plant, env_extra)
        runs = out / "service" / env_extra.get("G1REACH_RUNS_DIR", "runs")
    (out / "config.json").write_text(json.dumps({
        "minutes": args.minutes, "url": url, "plant": args.plant, "env": env_extra, "targets": args.targets,
        "seed": args.seed, "started_unix_s": time.time(), "host": os.uname().nodename, "cpus": os.cpu_count(),
        "git": subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True).stdout.strip()}, indent=1))
    print(f"soak: targets ({args.targets}) ...", flush=True)
    bodies = target_bodies(args.targets, args.seed)
    wait_ready(url, proc)
    # only targets the service admits (a rejection is not what this run measures)
    admitted = [b for b in bodies if httpx.post(f"{url}/reach", json={**b, "dry_run": True}, timeout=60.0).status_code == 200]
    print(f"soak: {len(admitted)} of {len(bodies)} targets admitted", flush=True)
    bodies = admitted
    pid = proc.pid if proc is not None else args.pid
    trials_f = (out / "trials.csv").open("w", newline="")
    samples_f = (out / "samples.csv").open("w", newline="")
    tw = csv.DictWriter(trials_f, TRIAL_FIELDS)
    sw = csv.DictWriter(samples_f, SAMPLE_FIELDS)
    tw.writeheader(); sw.writeheader()
    client = httpx.Client(timeout=120.0)
    t0 = time.monotonic()
    t_end = t0 + args.minutes * 60.0
    next_sample = t0
    next_report = t0 + 60.0
    i = 0
    stop = {"now": False}
    signal.signal(signal.SIGINT, lambda *_: stop.__setitem__("now", True))

    def sample(t: float) -> None:
        arch = dir_mb(runs / "archives") if runs else math.nan
        store = sum(f.stat().st_size for f in runs.glob("trials.sqlite*")) / 1e6 if runs else math.nan
        free = shutil.disk_usage(runs if runs else out).free / 1e6
        for p in (process_tree(pid) if pid else []):
            sw.writerow({"t_s": round(t - t0, 2), "reaches": i, "pid": p, "name": process_name(p),
                         "rss_mb": round(rss_mb(p), 2), "archives_mb": round(arch, 3), "store_mb": round(store, 3),
                         "free_mb": round(free, 1)})
        samples_f.flush()

    with PauseWitness() as witness:
        try:
            while time.monotonic() < t_end and not stop["now"]:
                now = time.monotonic()
                if now >= next_sample:
                    sample(now)
                    next_sample += SAMPLE_EVERY_S
                body = bodies[i % len(bodies)]
                t_req = time.monotonic()
                try:
                    r = client.post(f"{url}/reach?wait=true", json=body)
                    rec = r.json()
                except (httpx.HTTPError, ValueError) as exc:
                    rec = {"status": "http_error", "reason": repr(exc)}
                    r = None
                t_done = time.monotonic()
                res = rec.get("result") or {}
                lat, comp = res.get("lateness_s") or {}, res.get("compute_s") or {}
                paused = witness.paused_between(t_req, t_done, min_s=PAUSE_FLAG_S)
                ms = lambda v: round(v * 1e3, 3) if isinstance(v, (int, float)) else ""  # noqa: E731
                tw.writerow({
                    "i": i, "t_s": round(t_req - t0, 3), "trial_id": rec.get("id") or rec.get("trial_id", ""),
                    "status": rec.get("status", f"http_{r.status_code}" if r is not None else "?"),
                    "reason": rec.get("reason") or rec.get("error", ""), "duration_s": res.get("duration_s", ""),
                    "settled_s": (res.get("settled") or {}).get("duration_s", ""),
                    "lateness_p99_ms": ms(lat.get("p99")), "lateness_max_ms": ms(lat.get("max")),
                    "compute_p99_ms": ms(comp.get("p99")), "compute_max_ms": ms(comp.get("max")),
                    "energy_j": res.get("energy_j", ""), "final_position_error_m": res.get("final_position_error_m", ""),
                    "archive": "pruned" if res.get("archive_pruned") else (rec.get("archive_path") or ""),
                    "paused_ms": round(sum(b - a for a, b in paused) * 1e3, 1), "http_s": round(t_done - t_req, 3)})
                trials_f.flush()
                i += 1
                if r is not None and r.status_code in (409, 503) and rec.get("error") in ("fault_latched",):
                    print(f"soak: fault latched ({rec}); resetting", flush=True)
                    client.post(f"{url}/reset")
                if time.monotonic() >= next_report:
                    next_report += 60.0
                    tree = process_tree(pid) if pid else []
                    print(f"soak: {(time.monotonic() - t0) / 60:5.1f} min, {i} reaches, RSS "
                          f"{sum(rss_mb(p) for p in tree):.0f} MB ({len(tree)} processes), archives "
                          f"{dir_mb(runs / 'archives') if runs else math.nan:.0f} MB", flush=True)
            sample(time.monotonic())
        finally:
            trials_f.close()
            samples_f.close()
            client.close()
            if proc is not None:
                proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(30.0)
                except subprocess.TimeoutExpired:
                    proc.kill()
    if runs is not None:
        check_records(runs, out)
    return out


def check_records(runs: Path, out: Path) -> None:
    """Every trial record still says where its archive is or that it was pruned."""
    import sqlite3

    db = sqlite3.connect(f"file:{runs / 'trials.sqlite'}?mode=ro", uri=True)
    rows = db.execute("select id, status, archive_path, result_json from trials").fetchall()
    db.close()
    missing = []
    for tid, status, path, result in rows:
        if status in ("rejected",):
            continue
        res = json.loads(result) if result else {}
        if res.get("archive_pruned"):
            continue
        if not path or not Path(path if Path(path).is_absolute() else runs.parent / path).is_file():
            missing.append(tid)
    (out / "records.json").write_text(json.dumps({"records": len(rows), "archive_unaccounted": missing}, indent=1))


# ------------------------------------------------------------------ analysis
def _read(path: Path) -> list[dict]:
    with path.open() as f:
        return list(csv.DictReader(f))


def _f(x: str) -> float:
    try:
        return float(x)
    except (TypeError, ValueError):
        return math.nan


def analyse(out: Path) -> dict:
    trials, samples = _read(out / "trials.csv"), _read(out / "samples.csv")
    cfg = json.loads((out / "config.json").read_text()) if (out / "config.json").exists() else {}
    t = np.array([_f(s["t_s"]) for s in samples])
    times = np.unique(t)
    names = sorted({s["name"] for s in samples})
    per = {n: np.array([sum(_f(s["rss_mb"]) for s in samples if _f(s["t_s"]) == tt and s["name"] == n)
                        for tt in times]) for n in names}
    total = np.sum([per[n] for n in names], axis=0) if names else np.zeros(0)
    disk = {k: np.array([next(_f(s[k]) for s in samples if _f(s["t_s"]) == tt) for tt in times])
            for k in ("archives_mb", "store_mb", "free_mb")}
    warm = times >= WARMUP_MIN * 60.0

    def growth(y: np.ndarray) -> dict:
        if warm.sum() < 3:
            return {"per_hour": None, "after_warmup": None}
        x, v = times[warm] / 3600.0, y[warm]
        slope = float(np.polyfit(x, v, 1)[0])
        return {"per_hour": slope, "after_warmup": float(np.median(v[-3:]) - np.median(v[:3]))}

    ok_trials = [tr for tr in trials if tr["status"] in ("succeeded", "failed", "aborted")]
    lat = np.array([_f(tr["lateness_p99_ms"]) for tr in ok_trials])
    comp = np.array([_f(tr["compute_p99_ms"]) for tr in ok_trials])
    paused = np.array([_f(tr["paused_ms"]) > 0 for tr in ok_trials])
    t_tr = np.array([_f(tr["t_s"]) for tr in ok_trials])

    def med(a, sel) -> float | None:
        v = a[sel & ~paused & np.isfinite(a)]
        return float(np.median(v)) if v.size else None

    n = len(ok_trials)
    idx = np.arange(n)
    early, late = (idx >= 100) & (idx < 200), idx >= n - 100
    first10, last10 = t_tr < 600.0, t_tr >= (t_tr.max() - 600.0 if n else 0)
    outcomes: dict[str, int] = {}
    for tr in trials:
        k = f"{tr['status']}/{tr['reason']}"
        outcomes[k] = outcomes.get(k, 0) + 1
    minutes = float(times.max() / 60.0) if times.size else 0.0
    budget = float(cfg.get("env", {}).get("G1REACH_ARCHIVE_MAX_MB", 2000.0))
    records = json.loads((out / "records.json").read_text()) if (out / "records.json").exists() else {}
    summary = {
        "minutes": minutes, "reaches": len(trials), "config": cfg,
        "rss_mb": {"start": float(total[0]) if total.size else None, "end": float(total[-1]) if total.size else None,
                   "total": growth(total), **{n: growth(per[n]) for n in names}},
        "disk_mb": {k: {"end": float(v[-1]) if v.size else None, "max": float(np.nanmax(v)) if v.size else None,
                        **growth(v)} for k, v in disk.items()},
        "lateness_p99_ms": {"median_trials_100_200": med(lat, early), "median_last_100": med(lat, late),
                            "median_first_10_min": med(lat, first10), "median_last_10_min": med(lat, last10),
                            "p99_of_p99_first_10_min": float(np.nanpercentile(lat[first10 & ~paused], 99))
                            if (first10 & ~paused).any() else None,
                            "p99_of_p99_last_10_min": float(np.nanpercentile(lat[last10 & ~paused], 99))
                            if (last10 & ~paused).any() else None},
        "compute_p99_ms": {"median_first_10_min": med(comp, first10), "median_last_10_min": med(comp, last10)},
        "paused_trials": int(paused.sum()), "outcomes": outcomes, "records": records,
    }
    g = summary["rss_mb"]["total"]["after_warmup"]
    e, l_ = summary["lateness_p99_ms"]["median_trials_100_200"], summary["lateness_p99_ms"]["median_last_100"]
    summary["acceptance"] = {
        "rss_growth_after_warmup_mb": g, "rss_ok": g is not None and g <= RSS_GROWTH_MAX_MB * max(minutes, 60) / 60,
        "lateness_ratio": (l_ / e) if (e and l_) else None,
        "lateness_ok": bool(e and l_ and l_ <= LATENESS_RATIO_MAX * e and l_ <= LATENESS_P99_MAX_MS),
        # a refusal at admission (422: the path from where the arm now is collides) is a
        # correct answer, not a failed reach; every reach that ran must have succeeded
        "outcomes_ok": all(k.startswith("succeeded/") or k.startswith("http_422/") for k in outcomes),
        "refused_at_admission": int(sum(v for k, v in outcomes.items() if k.startswith("http_422/"))),
        "archive_budget_mb": budget, "archive_max_mb": summary["disk_mb"]["archives_mb"]["max"],
        "archive_ok": summary["disk_mb"]["archives_mb"]["max"] is not None
        and summary["disk_mb"]["archives_mb"]["max"] <= budget,
        "records_ok": records.get("archive_unaccounted") == [] if records else None,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    plot(out, times, per, total, disk, t_tr, lat, comp, paused)
    return summary


def plot(out: Path, times, per, total, disk, t_tr, lat, comp, paused) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(2, 2, figsize=(12, 7), sharex=True)
    m = times / 60.0
    for n, y in per.items():
        ax[0, 0].plot(m, y, label=n)
    ax[0, 0].plot(m, total, "k", lw=2, label="total")
    ax[0, 0].axvline(WARMUP_MIN, color="grey", ls=":")
    ax[0, 0].set_ylabel("RSS [MB]"); ax[0, 0].legend(); ax[0, 0].set_title("memory of the service's processes")
    ax[0, 1].plot(m, disk["archives_mb"], label="archives"); ax[0, 1].plot(m, disk["store_mb"], label="SQLite")
    ax[0, 1].set_ylabel("[MB]"); ax[0, 1].legend(); ax[0, 1].set_title("disk")
    tm = t_tr / 60.0
    ax[1, 0].plot(tm[~paused], lat[~paused], ".", ms=3, label="trial lateness p99")
    ax[1, 0].plot(tm[paused], lat[paused], "x", ms=4, color="red", label="VM paused in the trial")
    ax[1, 0].set_ylabel("[ms]"); ax[1, 0].set_xlabel("minutes"); ax[1, 0].legend(); ax[1, 0].set_yscale("log")
    ax[1, 0].set_title("tick lateness p99 per trial")
    ax[1, 1].plot(tm, comp, ".", ms=3)
    ax[1, 1].set_ylabel("[ms]"); ax[1, 1].set_xlabel("minutes"); ax[1, 1].set_yscale("log")
    ax[1, 1].set_title("tick compute p99 per trial")
    fig.tight_layout()
    fig.savefig(out / "soak.png", dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--minutes", type=float, default=60.0)
    p.add_argument("--out", default=str(REPO / "results" / "soak" / time.strftime("%Y%m%d-%H%M%S")))
    p.add_argument("--url", help="a running service instead of starting one (then --pid and --runs-dir)")
    p.add_argument("--pid", type=int, help="with --url: the service's pid (RSS of its process tree)")
    p.add_argument("--runs-dir", help="with --url: its runs directory (disk)")
    p.add_argument("--plant", help="plant specification TOML for g1reach serve --plant")
    p.add_argument("--env", action="append", default=[], metavar="KEY=VALUE",
                   help="environment of the started service, e.g. G1REACH_ARCHIVE_MAX_MB=200")
    p.add_argument("--targets", type=int, default=TARGETS)
    p.add_argument("--seed", type=int, default=SEED)
    p.add_argument("--analyse", metavar="OUT", help="only analyse an earlier run's CSVs")
    args = p.parse_args(argv)
    out = Path(args.analyse) if args.analyse else run(args)
    if args.analyse and (out / "service" / "runs" / "trials.sqlite").exists():
        check_records(out / "service" / "runs", out)
    s = analyse(out)
    print(json.dumps({k: s[k] for k in ("minutes", "reaches", "rss_mb", "lateness_p99_ms", "outcomes",
                                        "acceptance")}, indent=1))
    print(f"soak: {out / 'summary.json'}, {out / 'soak.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
