"""g1reach robustness: conditions run once (resumable), summary JSON and plot."""

import json

from training.robustness import ABLATIONS, conditions, run_robustness, summarise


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
