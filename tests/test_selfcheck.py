"""The actor's self-checks: a wrong copy fails loudly, kernel noise never does, no torch needed."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from policy_runtime.actor import PolicyCardError, default_policy_path, load_actor
from policy_runtime.selfcheck import (SIGMA_MULTIPLE, U_FLOAT32, U_FLOAT64, SelfCheckError, arm_kinematics_check,
                                      compare, reference_observations, rounding_sigma)
from policy_runtime.startup_checks import run_all_checks

REPO = Path(__file__).resolve().parents[1]


def _copy_shipped(tmp_path: Path) -> Path:
    src = default_policy_path()
    for suffix in (".pt", ".npz", ".json"):
        shutil.copy(src.with_suffix(suffix), tmp_path / f"m{suffix}")
    return tmp_path / "m.pt"


def _rewrite_npz(path: Path, change) -> None:
    """Change the .npz's arrays and record the new digest in the card, as a careless
    re-export would: only the numeric checks can then tell."""
    from policy_runtime.actor import sha256_file

    with np.load(path.with_suffix(".npz")) as z:
        arrays = {k: z[k].copy() for k in z.files}
    change(arrays)
    np.savez(path.with_suffix(".npz"), **arrays)
    card = json.loads(path.with_suffix(".json").read_text())
    card["weights_npz"]["sha256"] = sha256_file(path.with_suffix(".npz"))
    path.with_suffix(".json").write_text(json.dumps(card))


def test_shipped_actors_pass_every_check_with_a_margin():
    results, failure = run_all_checks()
    assert failure is None
    names = {r["name"] for r in results}
    assert {"arm_fk_pinocchio_vs_mujoco", "npz_float64_vs_card_reference", "float64_batch_vs_single"} <= names
    assert all(r["passed"] and (r["margin"] is None or r["margin"] >= 1.0) for r in results)


@pytest.mark.parametrize("change,check", [
    # two hidden neurons swapped in one layer only: same shapes, another function
    (lambda a: a.__setitem__("latent_pi.0.weight", a["latent_pi.0.weight"][[1, 0, *range(2, 256)]]),
     "npz_float64_vs_card_reference"),
    # one weight off by a float32 ulp's thousandfold: a lossy copy
    (lambda a: a["mu.weight"].__setitem__((3, 17), a["mu.weight"][3, 17] * np.float32(1 + 1e-4)),
     "npz_float64_vs_card_reference"),
])
def test_a_wrong_copy_fails_the_float64_check_and_names_it(tmp_path, change, check):
    pt = _copy_shipped(tmp_path)
    _rewrite_npz(pt, change)
    with pytest.raises(SelfCheckError) as exc:
        load_actor(pt, torch_check=False)
    r = exc.value.result
    assert r.name == check and not r.passed and r.max_abs_diff > 1e3 * r.tolerance
    msg = str(exc.value)
    assert check in msg and "at observation" in msg and "Re-export" in msg


def test_a_transposed_square_layer_fails_the_numeric_check(tmp_path):
    pt = _copy_shipped(tmp_path)
    _rewrite_npz(pt, lambda a: a.__setitem__("latent_pi.2.weight", np.ascontiguousarray(a["latent_pi.2.weight"].T)))
    with pytest.raises(SelfCheckError) as exc:
        load_actor(pt, torch_check=False)
    assert exc.value.result.name == "npz_float64_vs_card_reference"


def test_a_missing_layer_is_refused_by_the_card(tmp_path):
    pt = _copy_shipped(tmp_path)
    _rewrite_npz(pt, lambda a: (a.pop("latent_pi.2.weight"), a.pop("latent_pi.2.bias")))
    with pytest.raises(PolicyCardError) as exc:
        load_actor(pt, torch_check=False)
    assert exc.value.field == "weights_npz.arrays"


def test_a_pt_from_another_export_fails_the_torch_check(tmp_path):
    pytest.importorskip("torch")
    import torch

    from policy_runtime.actor import sha256_file

    pt = _copy_shipped(tmp_path)
    state = torch.load(pt, weights_only=True)
    state["mu.bias"] = state["mu.bias"] + 1e-3
    torch.save(state, pt)
    card = json.loads(pt.with_suffix(".json").read_text())
    card["weights_sha256"] = sha256_file(pt)
    pt.with_suffix(".json").write_text(json.dumps(card))
    with pytest.raises(SelfCheckError) as exc:
        load_actor(pt, torch_check=True)
    assert exc.value.result.name == "pt_float64_vs_npz_float64"


def test_the_rounding_model_bounds_float32_kernels_here():
    """The float32 tolerance's model (selfcheck docstring) holds for numpy's and torch's
    float32 kernels on this machine: measured |float32 - float64| stays below one sigma x 2
    (the docstring's measurements: <= 1.06), far below the SIGMA_MULTIPLE used."""
    actor = load_actor(torch_check=False)
    obs = reference_observations(actor.obs_spec.dim, 256)
    exact = actor.act(obs)
    sigma = rounding_sigma(actor.layers, obs, U_FLOAT32)
    x = obs
    for k, (W, b) in enumerate(actor.layers):
        x = x @ W.T + b
        x = np.maximum(x, 0) if k < len(actor.layers) - 1 else np.tanh(x)
    assert x.dtype == np.float32
    ratio = np.abs(x - exact) / (sigma + U_FLOAT32)
    assert ratio.max() < SIGMA_MULTIPLE / 3
    assert np.abs(x - exact).max() > 1e-8  # it did compute in float32
    # float64: the same model, the same bound
    s64 = rounding_sigma(actor.layers, obs, U_FLOAT64)
    single = np.array([actor.act1(o) for o in obs.astype(np.float64)])
    assert compare("f64", single, exact, s64, U_FLOAT64, "", "").passed


def test_compare_reports_the_worst_element_and_the_margin():
    a = np.zeros((2, 7))
    b = a.copy()
    b[1, 3] = 1e-3
    r = compare("x", a, b, np.full((2, 7), 1e-6), U_FLOAT32, "what", "hint")
    assert not r.passed and r.worst[:2] == (1, 3) and r.max_abs_diff == pytest.approx(1e-3)
    assert r.margin == pytest.approx(r.tolerance / 1e-3)
    same = compare("y", a, a, np.full((2, 7), 1e-6), U_FLOAT32, "", "")
    assert same.passed and same.margin == float("inf")


def test_arm_kinematics_check_passes():
    r = arm_kinematics_check()
    assert r.passed and r.max_abs_diff < r.tolerance


def _no_torch_env() -> dict:
    """A subprocess environment in which torch and SB3 cannot be imported (as on the robot PC)."""
    blocker = REPO / "tests" / "_no_torch"
    return {**os.environ, "PYTHONPATH": f"{blocker}{os.pathsep}{REPO}"}


def test_service_admission_and_eval_run_without_torch(tmp_path):
    """The robot-PC install has no torch and no SB3: the shipped actor loads, the service
    admits and runs a reach, eval runs the policy, and a training command names its extra."""
    env = _no_torch_env()
    code = r'''
import sys
from service.settings import ServiceSettings
from service.trials import TrialManager, ReachRequest
s = ServiceSettings(backend="kinematic", realtime=False, telemetry=False, rerun=False, runs_dir=sys.argv[1])
m = TrialManager(s)
m.start()
try:
    out, _ = m.submit(ReachRequest([0.3, 0.25, 0.13], [1.0, 0.0, 0.0, 0.0]), None)
    rec = m.wait(out["trial_id"], 60.0)
    print("STATUS", rec.status, m.actor.checks[0].name)
finally:
    m.close()
assert "torch" not in sys.modules and "stable_baselines3" not in sys.modules, "torch was imported"
'''
    p = subprocess.run([sys.executable, "-c", code, str(tmp_path / "runs")], env=env, capture_output=True, text=True,
                       timeout=300, cwd=tmp_path)
    assert p.returncode == 0, p.stderr[-3000:]
    assert "STATUS succeeded npz_float64_vs_card_reference" in p.stdout
    p = subprocess.run([sys.executable, "-m", "cli.main", "eval", "--controller", "policy", "--episodes", "3",
                        "--json", str(tmp_path / "e.json")], env=env, capture_output=True, text=True, timeout=300,
                       cwd=tmp_path)
    assert p.returncode == 0, p.stderr[-3000:]
    assert json.loads((tmp_path / "e.json").read_text())["episodes"] == 3
    p = subprocess.run([sys.executable, "-m", "cli.main", "train", "--out", str(tmp_path / "t")], env=env,
                       capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert p.returncode == 2
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "pip install 'g1reach[train]'" in lines[0], p.stderr
