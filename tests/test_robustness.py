"""g1reach robustness: conditions run once (resumable), summary JSON and plot."""

import json

import pytest

from training.robustness import ABLATIONS, COMBINED_RANGES, PLANT_ABLATIONS, conditions, run_robustness, summarise


def test_small_run_writes_summary_and_resumes(tmp_path):
    out = tmp_path / "rb"
    r = run_robustness(out, episodes=2, seed=3, hold_s=0.2, conditions=["nominal", "delay"], workers=1,
                       progress=False)
    assert [row["condition"] for row in r["rows"]] == ["nominal", "delay"]
    for row in r["rows"]:
        assert row["n"] == 2 and row["entry_success_pct"] == 100.0
        assert row["hold_drift_max_mm"] >= 0 and row["settled_energy_j"] >= row["entry_energy_j"]
    doc = json.loads((out / "conditions" / "delay.json").read_text())
    assert doc["plant"]["command_delay_ticks"] == 2 and len(doc["rows"]) == 2
    assert (out / "robustness.png").stat().st_size > 10_000
    before = (out / "conditions" / "delay.json").stat().st_mtime_ns
    run_robustness(out, episodes=2, seed=3, hold_s=0.2, conditions=["delay"], workers=1, progress=False)
    assert (out / "conditions" / "delay.json").stat().st_mtime_ns == before  # resumed: not run again
    assert json.loads((out / "conditions" / "delay.json").read_text())["collisions"] is True  # the service's default
    r = run_robustness(out, episodes=2, seed=3, hold_s=0.2, conditions=["delay"], workers=1, progress=False,
                       collisions=False)  # another campaign: the arm alone, run again
    assert json.loads((out / "conditions" / "delay.json").read_text())["collisions"] is False
    assert r["collisions"] is False


def test_plant_ablations_take_one_cost_away(tmp_path):
    free = PLANT_ABLATIONS["frictionless"](5)
    assert free.damping_scale == 0.0 and free.frictionloss_scale == 0.0 and free.randomize is None
    assert free.payload_kg == 0.0 and free.link_mass_scale == 1.0 and free.command_delay_ticks == 0
    known = PLANT_ABLATIONS["combined_known_gravity"](5)
    gone = {"payload_kg", "payload_com_radius_m", "link_mass_scale"}
    assert set(COMBINED_RANGES) - set(known.randomize.ranges) == gone and known.randomize.seed == 5
    assert all(known.randomize.ranges[k] == v for k, v in COMBINED_RANGES.items() if k not in gone)
    drawn = [known.sample_episode(i) for i in range(20)]
    assert all(p.payload_kg == 0.0 and p.link_mass_scale == 1.0 for p in drawn)
    assert len({p.damping_scale for p in drawn}) == 20  # the other axes still vary
    r = run_robustness(tmp_path / "rb", episodes=2, seed=3, hold_s=0.2, conditions=["frictionless"], workers=1,
                       progress=False, collisions=False)
    assert [row["condition"] for row in r["rows"]] == ["frictionless"] and r["rows"][0]["n"] == 2
    doc = json.loads((tmp_path / "rb" / "conditions" / "frictionless.json").read_text())
    assert doc["plant"]["damping_scale"] == 0.0 and doc["plant"]["frictionloss_scale"] == 0.0
    with pytest.raises(ValueError, match="frictionless"):  # the known names are listed
        run_robustness(tmp_path / "rb2", episodes=2, seed=3, conditions=["frictionles"], workers=1, progress=False)


def test_conditions_and_summary():
    c = conditions(5)
    assert c["nominal"].is_nominal and c["combined"].randomize.seed == 5
    assert set(ABLATIONS) == {"combined_no_integral"}
    rows = [{"entered": True, "settled": True, "settle_position_error_m": 0.002, "settle_orientation_error_rad": 0.01,
             "settle_ticks": 150, "entry_energy_j": 10.0, "settle_energy_j": 15.0, "hold_drift_m": 0.001,
             "hold_final_position_error_m": 0.001, "hold_trip": None, "reason": "success"},
            {"entered": True, "settled": True, "settle_position_error_m": 0.02, "settle_orientation_error_rad": 0.01,
             "settle_ticks": 250, "entry_energy_j": 12.0, "settle_energy_j": 19.0, "hold_drift_m": 0.004,
             "hold_final_position_error_m": 0.003, "hold_trip": None, "reason": "success"}]
    s = summarise("x", rows, nominal_energy_j=10.0)
    assert s["settled_success_pct"] == 100.0 and s["settled_within_acceptance_pct"] == 50.0
    assert s["entry_energy_vs_nominal"] == 1.1 and s["hold_drift_max_mm"] == 4.0


def test_with_admission_a_refused_target_is_counted_and_not_run():
    """Campaigns with the body run the service's admission first: a target inside the torso
    is refused with its reason (as POST /reach would) and not run; the admitted one runs to
    admission's IK goal on admission's plan; the metrics are over the admitted episodes."""
    import numpy as np

    from arm import load_arm_model
    from arm.kinematics import matrix_to_quat_wxyz
    from policy_runtime.admission import ReachAdmission
    from policy_runtime.energy import build_power_model
    from policy_runtime.loop import LoopConfig
    from safety.admission import AdmissionLimits
    from training.dynamics_eval import run_loop_episodes
    from training.targets import TargetSet

    arm = load_arm_model()
    q0 = arm.q_centre_rad.copy()
    q_goal = q0 + np.array([0.3, 0.1, 0.0, -0.3, 0.0, 0.1, 0.0])
    p_goal, R_goal = arm.fk(q_goal)
    p_torso = np.array([0.0, 0.0, 0.25])  # in the torso, the pelvis frame [m]
    targets = TargetSet(np.array([q_goal, q_goal]), np.array([p_goal, p_torso]), np.array([R_goal, R_goal]),
                        np.array([q0, q0]))
    m = run_loop_episodes("min_energy", targets, "mujoco", hold_ticks=10, progress=False, keep_rows=True,
                          collisions=True, admission=True)
    assert m["admission"]["targets"] == 2 and m["admission"]["admitted"] == 1
    assert m["admission"]["refused"] == {"self_collision": 1}
    refused = m["admission"]["refused_episodes"][0]
    assert refused["episode"] == 1 and refused["where"] == "target_point" and refused["pair"]
    assert m["episodes"] == 1 and [r["episode"] for r in m["rows"]] == [0]
    row = m["rows"][0]
    assert row["reason"] == "success" and row["min_energy"]["ran"] == "plan"
    # the plan it ran is admission's own (the same solve from the same state)
    ref = ReachAdmission(arm, build_power_model(arm), AdmissionLimits(), 0.01).job(
        p_goal.tolist(), matrix_to_quat_wxyz(R_goal).tolist(), "pelvis", q0, "min_energy", LoopConfig(), [])
    assert ref[0] == "ok" and row["min_energy"]["duration_s"] == ref[1]["min_energy"]["duration_s"]


def test_clear_starts_redraw_only_the_starts_inside_the_margin():
    """The paper's start distribution puts some starts inside the G1's body; with the body a
    campaign redraws those (the robot never stands in itself) and keeps the targets."""
    import numpy as np

    from arm import load_arm_model
    from arm.collision import CollisionModel
    from safety.admission import COLLISION_MARGIN_M
    from training.robustness import reachable_targets

    body = CollisionModel(load_arm_model())
    a = reachable_targets(12, 2026)
    b = reachable_targets(12, 2026, clear_starts=True)
    before = np.array([body.clearance(q).distance_m for q in a.q_init_rad])
    after = np.array([body.clearance(q).distance_m for q in b.q_init_rad])
    inside = before < COLLISION_MARGIN_M
    assert inside.any()  # the premise: this seed draws starts in the body
    assert (after >= COLLISION_MARGIN_M).all()
    np.testing.assert_array_equal(a.q_init_rad[~inside], b.q_init_rad[~inside])
    np.testing.assert_array_equal(a.p_target_m, b.p_target_m)


def _spy_admission_starts(monkeypatch) -> list:
    """The start (q [rad], dq [rad/s]) of every admission job, in order (a spy on the one
    thing these tests isolate: where admission plans from)."""
    import numpy as np

    from policy_runtime.admission import ReachAdmission

    starts, job = [], ReachAdmission.job

    def spy(self, position_m, orientation_wxyz, frame, q_now_rad, *args, **kwargs):
        starts.append((np.array(q_now_rad, float), np.array(kwargs.get("dq_now_rad_s") or np.zeros(7), float)))
        return job(self, position_m, orientation_wxyz, frame, q_now_rad, *args, **kwargs)

    monkeypatch.setattr(ReachAdmission, "job", spy)
    return starts


def test_with_a_pre_hold_the_reach_starts_from_a_held_arm_not_a_falling_one(monkeypatch):
    """Through admission, a campaign holds each start first, as the service admits reaches to
    an arm that holds: on a plant with a payload the model does not know, the integral learns
    it during the hold, and the reach then follows its plan from the first tick, where without
    the hold the hand falls behind the plan as it leaves. Admission plans from the state the
    hold measured (not the start at rest)."""
    import numpy as np

    from arm import load_arm_model
    from sim_backend.plant import PlantSpec
    from training.dynamics_eval import run_loop_episodes
    from training.targets import TargetSet

    arm = load_arm_model()
    q0 = arm.q_centre_rad.copy()
    q_goal = q0 + np.array([0.3, 0.1, 0.0, -0.3, 0.0, 0.1, 0.0])
    p_goal, R_goal = arm.fk(q_goal)
    targets = TargetSet(q_goal[None], p_goal[None], R_goal[None], q0[None])
    plant = PlantSpec(payload_kg=0.5, payload_com_m=(0.05, 0.0, 0.0))
    starts = _spy_admission_starts(monkeypatch)
    # both reaches to the IK's posture: the goal posture's choice may pick another posture from
    # each start (a different reach), and this compares one reach held and not held
    from functools import partialmethod

    from policy_runtime.admission import ReachAdmission

    monkeypatch.setattr(ReachAdmission, "__init__", partialmethod(ReachAdmission.__init__, goal_posture=False))

    def lag_m(m) -> float:
        """The hand's largest distance from the plan's reference in the reach's first 0.1 s [m]
        (the plan barely moves yet: its speed and acceleration start at zero)."""
        tr = m["traces"][0]
        return max(float(np.linalg.norm(arm.fk(q)[0] - arm.fk(r)[0])) for q, r in zip(tr["q"][:10], tr["q_target"][:10]))

    at_rest = run_loop_episodes("min_energy", targets, "mujoco", plant=plant, hold_ticks=10, progress=False,
                                keep_rows=True, keep_traces=True, collisions=True, admission=True)
    held = run_loop_episodes("min_energy", targets, "mujoco", plant=plant, hold_ticks=10, progress=False,
                             keep_rows=True, keep_traces=True, collisions=True, admission=True, pre_hold_ticks=150)
    assert len(starts) == 2
    np.testing.assert_array_equal(starts[0][0], q0)
    assert not np.array_equal(starts[1][0], q0)  # the held state, as measured
    # measured: 6.6 mm at rest, 2.2 mm held (a factor 3 where 2 is asserted; MuJoCo on another
    # CPU's kernels moves these by far less than a millimetre)
    assert lag_m(held) < 0.5 * lag_m(at_rest)
    for m in (at_rest, held):
        row = m["rows"][0]
        assert row["settled"] and "phase" not in row


@pytest.mark.filterwarnings("error::RuntimeWarning")
def test_a_trip_in_the_pre_hold_is_the_episodes_row_and_nothing_is_admitted(monkeypatch):
    """A start the runtime guard trips on while it holds (7 mm from the body, a plant whose
    speed noise reads as closing in) ends the episode before admission: its row is aborted,
    with the guard's reason and ``phase: pre_hold``; no admission job ran."""
    import numpy as np

    from arm import load_arm_model
    from arm.collision import CollisionModel
    from sim_backend.plant import PlantSpec
    from training.dynamics_eval import run_loop_episodes
    from training.robustness import reachable_targets
    from training.targets import TargetSet

    arm = load_arm_model()
    body = CollisionModel(arm)
    draws = reachable_targets(40, 2026)
    d = np.array([body.clearance(q).distance_m for q in draws.q_init_rad])
    k = int(np.argmin(np.where(d > 0.0, d, np.inf)))
    assert d[k] < 0.008  # the premise: the paper's starts include one this close (measured 6.6 mm)
    targets = TargetSet(draws.q_goal_rad[k:k + 1], draws.p_target_m[k:k + 1], draws.R_target[k:k + 1],
                        draws.q_init_rad[k:k + 1])
    starts = _spy_admission_starts(monkeypatch)
    m = run_loop_episodes("min_energy", targets, "mujoco", plant=PlantSpec(dq_noise_rad_s=0.05), hold_ticks=10,
                          progress=False, keep_rows=True, collisions=True, admission=True, pre_hold_ticks=200)
    assert starts == []
    row = m["rows"][0]
    assert row["status"] == "aborted" and row["reason"] == "collision_imminent" and row["phase"] == "pre_hold"
    # the episode never ticked its reach: its per-joint means are null, not numpy's NaN of an
    # empty mean (a warning and a NaN in the campaign's JSON before)
    assert m["per_joint"]["dq_abs_mean_rad_s"] is None and m["per_joint"]["tau_abs_mean_nm"] is None
