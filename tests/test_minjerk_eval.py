"""Min-jerk baseline (app:minjerk) and the evaluation command."""

import json
import subprocess
import sys

import numpy as np
import pytest

from policy_runtime.minjerk import plan_min_jerk
from training.evaluation import evaluate

REQUIRED = ["success_rate", "energy_j", "energy_success_j", "duration_s", "planned_duration_s",
            "final_position_error_m", "final_orientation_error_rad", "msj_rad2_s6", "saturation_fraction",
            "energy_terms_j", "per_joint"]


def test_min_jerk_profile(rng):
    q0 = rng.uniform(-1, 1, (5, 7))
    q1 = rng.uniform(-1, 1, (5, 7))
    plan = plan_min_jerk(q0, q1, 2.5)
    np.testing.assert_allclose(plan.position(0.0), q0)
    np.testing.assert_allclose(plan.position(plan.duration_s), q1)
    np.testing.assert_allclose(plan.position(plan.duration_s + 1.0), q1)
    peak = np.abs(plan.velocity(plan.duration_s / 2)).max(axis=1)
    np.testing.assert_allclose(peak, 2.5, rtol=1e-12)
    # velocity is the derivative of position
    t = 0.3 * plan.duration_s
    h = 1e-6
    np.testing.assert_allclose((plan.position(t + h) - plan.position(t - h)) / (2 * h), plan.velocity(t), atol=1e-5)


def test_min_jerk_evaluation_succeeds_within_tolerance():
    m = evaluate("minjerk", 200, seed=11, progress=False)
    for key in REQUIRED:
        assert key in m
    assert m["success_rate"] == 1.0
    assert m["final_position_error_m"]["mean"] < 0.04
    assert m["final_orientation_error_rad"]["mean"] < 0.15
    # the oracle terminates before its plan ends (sec:minjerk_baseline)
    assert m["duration_s"]["mean"] < m["planned_duration_s"]["mean"]
    assert sum(m["energy_terms_j"].values()) == pytest.approx(m["energy_j"]["mean"], rel=1e-9)
    assert max(m["per_joint"]["dq_abs_max_rad_s"]) <= 2.5 + 1e-9
    assert m["energy_j"]["mean"] > 0


def test_cli_eval_writes_json(tmp_path):
    out = tmp_path / "mj.json"
    r = subprocess.run([sys.executable, "-m", "cli.main", "eval", "--controller", "minjerk", "--backend",
                        "kinematic", "--episodes", "20", "--seed", "0", "--json", str(out)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    m = json.loads(out.read_text())
    assert m["episodes"] == 20 and m["success_rate"] == 1.0
    assert "Success rate" in r.stdout


def test_cli_model_path():
    r = subprocess.run([sys.executable, "-m", "cli.main", "model", "path"], capture_output=True, text=True)
    assert r.returncode == 0
    from pathlib import Path

    p = Path(r.stdout.strip())
    assert p.is_absolute() and p.is_file() and p.suffix == ".xml"


def test_cli_bad_arguments():
    r = subprocess.run([sys.executable, "-m", "cli.main", "eval", "--controller", "minjerk", "--episodes", "0"],
                       capture_output=True, text=True)
    assert r.returncode != 0
