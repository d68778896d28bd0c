"""The minimum-energy oracle (issue 15): symbolic dynamics equal Pinocchio's, the solver
reaches its end condition within the limits and below min-jerk, the replay is the
kinematic environment's own accounting, the campaign resumes from its checkpoint."""

from __future__ import annotations

import json

import casadi as ca
import numpy as np
import pytest

from arm import load_arm_model
from policy_runtime.energy import build_power_model
from training.env import ReachEnvConfig
from training.evaluation import MinJerkBatchController, run_kinematic_episodes
from training.oracle.campaign import plan_table, replay, run_oracle
from policy_runtime.oracle.dynamics import symbolic_arm
from policy_runtime.oracle.problem import EndCondition, OracleOptions, OracleOptionsError, OracleProblem, min_jerk_guess
from training.targets import sample_target_set

#: Few intervals keep a solve at a few seconds in CasADi's virtual machine (no compiler).
TEST_INTERVALS = 8


@pytest.fixture(scope="module")
def arm():
    return load_arm_model()


@pytest.fixture(scope="module")
def power(arm):
    return build_power_model(arm)


def test_symbolic_rnea_and_fk_equal_pinocchio(arm):
    sym = symbolic_arm(arm)
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = rng.uniform(arm.q_min_rad, arm.q_max_rad)
        dq, ddq = rng.uniform(-2.5, 2.5, 7), rng.uniform(-40.0, 40.0, 7)
        np.testing.assert_allclose(np.asarray(sym.rnea(q, dq, ddq)).ravel(), arm.rnea(q, dq, ddq), atol=1e-10)
        p, R = sym.fk(q)
        p0, R0 = arm.fk(q)
        np.testing.assert_allclose(np.asarray(p).ravel(), p0, atol=1e-12)
        np.testing.assert_allclose(np.asarray(R), R0, atol=1e-12)


def test_symbolic_rnea_derivatives_match_finite_differences(arm):
    """What IPOPT differentiates: CasADi's Jacobian of the recursion against central
    differences of Pinocchio's RNEA (step 1e-6)."""
    sym = symbolic_arm(arm)
    x = ca.SX.sym("x", 21)
    jac = ca.Function("j", [x], [ca.jacobian(sym.rnea(x[:7], x[7:14], x[14:]), x)])
    rng = np.random.default_rng(1)
    x0 = np.concatenate([rng.uniform(arm.q_min_rad, arm.q_max_rad), rng.uniform(-2, 2, 7), rng.uniform(-20, 20, 7)])
    J = np.asarray(jac(x0))
    h = 1e-6
    fd = np.zeros((7, 21))
    for k in range(21):
        e = np.zeros(21); e[k] = h
        a, b = x0 + e, x0 - e
        fd[:, k] = (arm.rnea(a[:7], a[7:14], a[14:]) - arm.rnea(b[:7], b[7:14], b[14:])) / (2 * h)
    np.testing.assert_allclose(J, fd, atol=1e-6)


def test_options_refuse_the_net_metric_and_a_standby_power_without_the_battery_metric():
    with pytest.raises(OracleOptionsError) as e:
        OracleOptions(metric="net")
    assert e.value.field == "metric"
    with pytest.raises(OracleOptionsError) as e:
        OracleOptions(standby_w=20.0)
    assert e.value.field == "standby_w"
    with pytest.raises(OracleOptionsError):
        OracleOptions(intervals=1)
    assert OracleOptions(metric="battery", standby_w=20.0).standby_w == 20.0


def test_replay_of_min_jerk_is_the_environments_own_episode(arm, power):
    """The replay (tables of positions on the 100 Hz grid) gives the min-jerk baseline's
    episodes exactly: same steps, same success, same energy by term."""
    targets = sample_target_set(arm, 6, 11)
    _, mj = run_kinematic_episodes(MinJerkBatchController(), targets, ReachEnvConfig(), arm, progress=False, seed=11)
    tabs = [plan_table(targets.q_init_rad[j], targets.q_goal_rad[j], 0.01, 2.5) for j in range(6)]
    rp = replay(arm, power, targets, tabs, stop_at_success=True, hold_at_end=False)
    np.testing.assert_array_equal(rp.steps, mj.steps)
    np.testing.assert_array_equal(rp.success, mj.success)
    np.testing.assert_allclose(rp.net_j, mj.energy_j, rtol=0, atol=1e-9)
    for k, v in mj.terms_j.items():
        np.testing.assert_allclose(rp.terms_j[k], v, atol=1e-9)
    assert np.all(rp.speed_ratio <= 1.0 + 1e-9)


def test_replay_refuses_a_table_that_does_not_start_at_the_initial_state(arm, power):
    targets = sample_target_set(arm, 1, 3)
    bad = np.tile(targets.q_goal_rad[0], (5, 1))
    with pytest.raises(ValueError, match="start at"):
        replay(arm, power, targets, [bad], stop_at_success=False, hold_at_end=True)


def test_settled_solve_ends_at_rest_at_the_goal_within_limits_and_below_min_jerk(arm, power):
    """One SETTLED solve: IPOPT converges, the trajectory ends at the goal at rest, and its
    100 Hz replay respects every limit and costs less absolute energy than min-jerk."""
    o = OracleOptions(intervals=TEST_INTERVALS)
    prob = OracleProblem(arm, power, EndCondition.SETTLED, o)
    targets = sample_target_set(arm, 1, 5)
    q0, q1 = targets.q_init_rad[0], targets.q_goal_rad[0]
    sol = prob.solve(q0, min_jerk_guess(q0, q1, TEST_INTERVALS, 2.5), q_end_rad=q1)
    assert sol.solved, sol.status
    tr = sol.trajectory
    np.testing.assert_allclose(tr.q_rad[-1], q1, atol=1e-9)
    np.testing.assert_allclose(tr.dq_rad_s[-1], 0.0, atol=1e-9)
    assert o.duration_min_s - 1e-9 <= tr.duration_s <= o.duration_max_s + 1e-9
    assert np.all(np.abs(tr.dq_rad_s) <= 2.5 * (1 - o.limit_margin) + 1e-6)
    tab = tr.sample(0.01)
    tab[0] = q0
    rp = replay(arm, power, targets, [tab], stop_at_success=False, hold_at_end=True)
    mj = replay(arm, power, targets, [plan_table(q0, q1, 0.01, 2.5)], stop_at_success=False, hold_at_end=True)
    assert rp.tau_ratio[0] <= 1.0 and rp.speed_ratio[0] <= 1.0
    e_abs = rp.net_j[0] + power.baseline_w * rp.steps[0] * 0.01
    e_mj = mj.net_j[0] + power.baseline_w * mj.steps[0] * 0.01
    assert e_abs < e_mj
    # the solver's smoothed, continuous objective and the exact 100 Hz replay agree
    assert abs(sol.objective_j - e_abs) / e_abs < 0.05


def test_campaign_writes_every_key_never_above_min_jerk_and_resumes(arm, tmp_path):
    path = tmp_path / "oracle.json"
    o = OracleOptions(intervals=TEST_INTERVALS)
    out = run_oracle(2, 7, path, o, progress=False)
    doc = json.loads(path.read_text())
    assert doc["summary"]["ratio_policy_to_oracle"] == out["summary"]["region"]["ratio_policy_to_oracle"]
    for t in doc["targets"]:
        for key in ("energy_abs_oracle_j", "energy_abs_policy_j", "energy_abs_minjerk_j", "energy_net_oracle_j",
                    "energy_net_policy_j", "energy_net_minjerk_j", "duration_oracle_s", "duration_policy_s",
                    "duration_minjerk_s", "solve_s"):
            assert key in t
        for end in ("region", "settled"):
            d = t[end]
            assert d["energy_abs_oracle_j"] <= d["energy_abs_minjerk_j"] + 1e-9
            # absolute = net + the subtracted baseline over the duration
            assert d["energy_abs_oracle_j"] == pytest.approx(
                d["energy_net_oracle_j"] + doc["config"]["baseline_w"] * d["duration_oracle_s"], abs=1e-9)
    assert doc["summary"]["region"]["oracle_at_or_below_minjerk_pct"] == 100.0
    lines = (tmp_path / "oracle.json.partial.jsonl").read_text().splitlines()
    assert len(lines) == 2
    # a second run finds both solves in the checkpoint and solves nothing again
    run_oracle(2, 7, path, o, progress=False)
    assert len((tmp_path / "oracle.json.partial.jsonl").read_text().splitlines()) == 2


def test_cli_refuses_a_standby_power_with_the_absolute_metric_and_writes_nothing(tmp_path):
    from cli.main import main

    out = tmp_path / "o.json"
    with pytest.raises(SystemExit) as e:
        main(["oracle", "--episodes", "2", "--json", str(out), "--standby-w", "40", "--no-compile"])
    assert "standby_w" in str(e.value) and "battery" in str(e.value)
    assert not out.exists() and not (tmp_path / "o.json.partial.jsonl").exists()


def test_attractor_bound_is_at_or_below_the_constants_it_tried(arm):
    """The clairvoyant constant action is never worse than a = -1 and a = 0, which it tries,
    and its energy is the environment's own (replayed once more with that constant)."""
    from policy_runtime.actor import load_actor
    from training.config import env_config_from_card
    from training.oracle.attractor_bound import best_constant_actions, constant_action_energies

    cfg = env_config_from_card(load_actor(None, arm).card)
    ts = sample_target_set(arm, 2, 5)
    rows = best_constant_actions(ts, cfg, candidates=4, seed=1, arm=arm, progress=False)
    for j, r in enumerate(rows):
        assert r["energy_abs_best_constant_j"] <= min(r["energy_abs_constant_m1_j"], r["energy_abs_constant_0_j"]) + 1e-9
        again, _ = constant_action_energies(arm, cfg, ts, j, np.array([r["best_constant_action"]]), seed=1 + j)
        assert again[0] == pytest.approx(r["energy_abs_best_constant_j"], rel=1e-9)
    with pytest.raises(ValueError, match="attractor-gain"):
        best_constant_actions(ts, ReachEnvConfig(), candidates=4, arm=arm, progress=False)
