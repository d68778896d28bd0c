"""Campaigns on Ray (issue 28, deliverable 3): on a local two-CPU cluster started here
(``ray start --head --num-cpus 2 --block``, stopped by its pid at the end), a small
robustness campaign, a loop evaluation and the collision campaign's chains give the serial
run's JSON, a partial checkpoint (robustness, oracle, collision) is completed on Ray to the
same JSON, and a failing task names its item.
Without the flag Ray is never imported, and ``--ray`` without Ray says how to install it.

Compared: the robustness JSON (summary and every condition's per-episode rows) byte for
byte, and the loop evaluation's metrics whole (no wall-clock field in either: the loop
runs on a simulated clock); the oracle JSON without its wall-clock fields
(``training.oracle.settled_cap.TIMING_KEYS``: ``solve_s``, ``solve_wall_s_this_run``); the
collision records without ``admission_s``.
"""

from __future__ import annotations

import importlib.util
import json
import math
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from policy_runtime.oracle.problem import OracleOptions
from training.executors import CampaignTaskError, RayNotInstalled, SerialExecutor, make_executor
from training.oracle.settled_cap import strip_timings

REPO = Path(__file__).resolve().parents[1]
needs_ray = pytest.mark.skipif(importlib.util.find_spec("ray") is None,
                               reason="ray is not installed (the optional extra g1reach[ray]; CI installs it)")
#: The cluster's CPUs [-] (the issue's two-CPU cluster; this machine has two cores).
CLUSTER_CPUS = 2
#: How long the head may take to start [s] (measured ~5 s on the 2-core CI machine; margin).
HEAD_START_TIMEOUT_S = 90.0
#: A small robustness campaign: episodes per condition, hold [s], seed, conditions.
RB = dict(episodes=3, hold_s=0.3, seed=3, conditions=["nominal", "combined"], controller="policy", progress=False)
#: Few intervals keep an oracle solve at a few seconds in CasADi's virtual machine (as tests/test_oracle.py).
ORACLE_OPTIONS = OracleOptions(intervals=8)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def cluster():
    """A two-CPU head on loopback; its GCS address. Ray 2.61 authenticates with a token by
    default: this cluster's own (``RAY_AUTH_TOKEN``, for the head and this driver; nothing
    is written to ``~/.ray``). Stopped by signalling the ``ray start --block`` process (it
    stops what it started), then its process group by id."""
    ray_cli = Path(sys.executable).with_name("ray")
    temp = tempfile.mkdtemp(prefix="g1r-ray-", dir="/tmp")  # short: Ray's unix socket paths
    port = _free_port()
    token = secrets.token_hex(32)
    saved = {k: os.environ.get(k) for k in ("RAY_AUTH_TOKEN", "RAY_USAGE_STATS_ENABLED")}
    os.environ.update(RAY_AUTH_TOKEN=token, RAY_USAGE_STATS_ENABLED="0")
    log = Path(temp) / "ray_start.log"
    with log.open("w") as fh:
        proc = subprocess.Popen([str(ray_cli), "start", "--head", "--num-cpus", str(CLUSTER_CPUS), "--port", str(port),
                                 "--node-ip-address", "127.0.0.1", "--include-dashboard", "false", "--temp-dir", temp,
                                 "--disable-usage-stats", "--block"],
                                stdout=fh, stderr=subprocess.STDOUT, env=dict(os.environ), start_new_session=True,
                                cwd=str(REPO))

    def stop():
        import ray

        if ray.is_initialized():
            ray.shutdown()
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                pass
        try:
            os.killpg(proc.pid, signal.SIGKILL)  # anything of its group still there
        except ProcessLookupError:
            pass
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        shutil.rmtree(temp, ignore_errors=True)

    deadline = time.monotonic() + HEAD_START_TIMEOUT_S
    while "Ray runtime started" not in log.read_text() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.2)
    if "Ray runtime started" not in log.read_text():
        text = log.read_text()
        stop()
        pytest.fail("ray start --head did not start:\n" + text)
    yield f"127.0.0.1:{port}"
    stop()


def _robustness_docs(out: Path) -> dict:
    """The campaign's JSON files (summary and conditions), parsed."""
    return {p.relative_to(out).as_posix(): json.loads(p.read_text()) for p in sorted(out.rglob("*.json"))}


@pytest.fixture(scope="module")
def serial_robustness(tmp_path_factory):
    from training.robustness import run_robustness

    out = tmp_path_factory.mktemp("rb_serial")
    run_robustness(out, workers=1, **RB)
    return out


@needs_ray
def test_robustness_on_ray_is_the_serial_json(cluster, serial_robustness, tmp_path):
    from training.robustness import run_robustness

    out = tmp_path / "rb_ray"
    run_robustness(out, workers=1, ray_address=cluster, **RB)
    serial, on_ray = _robustness_docs(serial_robustness), _robustness_docs(out)
    assert set(on_ray) == {"robustness.json", "conditions/nominal.json", "conditions/combined.json"}
    assert on_ray == serial
    # byte for byte too: the same rows in the same (episode) order, nothing wall-clock
    for name in serial:
        assert (out / name).read_bytes() == (serial_robustness / name).read_bytes()
    # the combined plant really differs per episode (a campaign where the seeding matters)
    rows = on_ray["conditions/combined.json"]["rows"]
    assert len(rows) == RB["episodes"] and len({r["plant"]["payload_kg"] for r in rows}) == RB["episodes"]


@needs_ray
def test_a_partial_robustness_run_is_completed_on_ray(cluster, serial_robustness, tmp_path):
    """A run stopped after its first condition (its checkpoint: the condition file) resumes on Ray."""
    from training.robustness import run_robustness

    out = tmp_path / "rb_resume"
    (out / "conditions").mkdir(parents=True)
    shutil.copy(serial_robustness / "conditions" / "nominal.json", out / "conditions" / "nominal.json")
    before = (out / "conditions" / "nominal.json").stat().st_mtime_ns
    run_robustness(out, workers=1, ray_address=cluster, **RB)
    assert (out / "conditions" / "nominal.json").stat().st_mtime_ns == before  # not run again
    assert _robustness_docs(out) == _robustness_docs(serial_robustness)


@needs_ray
def test_oracle_resumed_on_ray_is_the_serial_json(cluster, tmp_path):
    """A stopped oracle run (one solve in its checkpoint and a line cut by the kill) is
    finished on Ray (the other solve a Ray task) to the serial run's JSON."""
    from training.oracle.campaign import run_oracle

    serial = run_oracle(2, 7, tmp_path / "serial.json", ORACLE_OPTIONS, progress=False)
    lines = (tmp_path / "serial.json.partial.jsonl").read_text().splitlines()
    first = next(line for line in lines if json.loads(line)["index"] == 0)
    (tmp_path / "part.json.partial.jsonl").write_text(first + "\n" + lines[1][: len(lines[1]) // 2])
    resumed = run_oracle(2, 7, tmp_path / "part.json", ORACLE_OPTIONS, progress=False, ray_address=cluster)
    assert strip_timings(resumed) == strip_timings(serial)
    assert strip_timings(json.loads((tmp_path / "part.json").read_text())) == \
        strip_timings(json.loads((tmp_path / "serial.json").read_text()))
    got = (tmp_path / "part.json.partial.jsonl").read_text().splitlines()
    assert json.loads(got[0]) == json.loads(first)  # kept, not solved again
    assert [json.loads(x)["index"] for x in got[2:]] == [1]  # after the cut line, on a line of its own


def _collision(out: Path, *extra: str) -> list[dict]:
    """benchmarks/collision_campaign.py, 4 targets in 2 chains; its records without the wall-clock admission_s."""
    r = subprocess.run([sys.executable, str(REPO / "benchmarks" / "collision_campaign.py"), "--n", "4", "--seed", "12",
                        "--chains", "2", "--out", str(out), *extra], cwd=str(REPO), capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    recs = [json.loads(line) for line in (out / "targets.jsonl").read_text().splitlines()]
    for rec in recs:
        rec.pop("admission_s")
    return recs


@needs_ray
def test_collision_campaign_chains_on_ray_are_the_serial_records(cluster, tmp_path):
    """``--chains 2``: the serial run's records; a run stopped after its first chain is
    finished on Ray (the second chain a Ray task) to the same records, in target order."""
    serial = _collision(tmp_path / "serial")
    assert [r["i"] for r in serial] == [0, 1, 2, 3]
    (tmp_path / "ray").mkdir()
    lines = (tmp_path / "serial" / "targets.jsonl").read_text().splitlines()
    (tmp_path / "ray" / "targets.jsonl").write_text("\n".join(lines[:2]) + "\n")
    shutil.copy(tmp_path / "serial" / "config.json", tmp_path / "ray" / "config.json")
    assert _collision(tmp_path / "ray", "--ray", cluster) == serial


@needs_ray
def test_loop_evaluation_on_ray_is_the_serial_metrics(cluster):
    """``g1reach eval --backend mujoco --ray``: the episodes in chunks as Ray tasks, the same
    metrics dict (nothing in it is wall-clock: the loop runs on a simulated clock)."""
    from training.dynamics_eval import evaluate_dynamics

    kw = dict(targets_kind="envelope", progress=False)
    serial = evaluate_dynamics("minjerk", 4, 5, **kw)
    on_ray = evaluate_dynamics("minjerk", 4, 5, ray_address=cluster, **kw)
    assert json.dumps(on_ray, sort_keys=True) == json.dumps(serial, sort_keys=True)
    assert on_ray["episodes"] == 4


@needs_ray
def test_a_failing_ray_task_names_its_item(cluster):
    with make_executor(1, cluster) as ex:
        assert ex.parallelism == CLUSTER_CPUS
        with pytest.raises(CampaignTaskError) as e:
            list(ex.map_unordered("demo", math.sqrt, [4.0, -1.0, 9.0], ["target 0", "target 1", "target 2"]))
    err = e.value
    assert (err.campaign, err.task, err.position, err.error_type) == ("demo", "target 1", 1, "ValueError")
    assert "target 1" in str(err) and "math domain error" in str(err)


@needs_ray
def test_cli_robustness_on_ray(cluster, serial_robustness, tmp_path):
    from cli.main import main

    out = tmp_path / "rb_cli"
    assert main(["robustness", "--episodes", str(RB["episodes"]), "--seed", str(RB["seed"]), "--hold-s",
                 str(RB["hold_s"]), "--conditions", *RB["conditions"], "--out", str(out), "--ray", cluster]) == 0
    assert _robustness_docs(out) == _robustness_docs(serial_robustness)


def test_a_failing_serial_task_names_its_item():
    with pytest.raises(CampaignTaskError) as e:
        list(SerialExecutor().map_unordered("demo", math.sqrt, [4.0, -1.0], ["target 0", "target 1"]))
    assert (e.value.task, e.value.error_type) == ("target 1", "ValueError")
    assert isinstance(e.value.__cause__, ValueError)


def test_eval_refuses_ray_for_the_batched_kinematic_environment():
    from cli.main import main

    with pytest.raises(SystemExit) as e:
        main(["eval", "--backend", "kinematic", "--episodes", "2", "--ray", "auto"])
    assert "--backend mujoco" in str(e.value)


def test_ray_flag_without_ray_says_how_to_install(monkeypatch, tmp_path):
    from cli.main import main

    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    with pytest.raises(RayNotInstalled):
        make_executor(1, "auto")
    with pytest.raises(SystemExit) as e:
        main(["robustness", "--episodes", "1", "--conditions", "nominal", "--out", str(tmp_path / "rb"),
              "--ray", "auto"])
    assert "g1reach[ray]" in str(e.value) and "--ray auto" in str(e.value)


def test_campaigns_without_the_flag_never_import_ray():
    code = ("import sys, cli.main, cli.evaluation, training.robustness, training.oracle.campaign, "
            "training.oracle.settled_cap, training.dynamics_eval, training.energy_plan_library, training.executors; "
            "from training.executors import make_executor; make_executor(2); make_executor(1); "
            "sys.exit(1 if 'ray' in sys.modules else 0)")
    r = subprocess.run([sys.executable, "-c", code], cwd=str(REPO), capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
