"""analysis.controller_ratio: two controllers on the same episodes, only where both settled."""

import json

import pytest

from analysis.controller_ratio import RatioInputError, compare_campaigns, compare_condition, main


def _row(ep, settled, net_j, ticks, entry_j=1.0, entry_ticks=50):
    return {"episode": ep, "settled": settled, "settle_energy_j": net_j, "settle_ticks": ticks,
            "entry_energy_j": entry_j, "entry_ticks": entry_ticks}


def _doc(controller, rows, condition="nominal", seed=7):
    return {"condition": condition, "episodes": 3, "seed": seed, "hold_ticks": 100, "collisions": True,
            "admission": True, "pre_hold_ticks": 250, "controller": controller, "rows": rows}


def test_pairs_only_episodes_both_settled_and_adds_the_baseline():
    a = _doc("min_energy", [_row(0, True, 8.0, 100, 5.0), _row(1, True, 2.0, 100), _row(2, False, 0.5, 300)])
    b = _doc("minjerk", [_row(0, True, 10.0, 200, 6.0), _row(1, False, 99.0, 300), _row(2, True, 12.0, 100)])
    r = compare_condition(a, b, baseline_w=2.0, dt_s=0.01)
    assert r.n_both_settled == 1  # episode 0 only: 1 did not settle for B, 2 not for A
    assert r.absolute_a_j == pytest.approx(8.0 + 2.0 * 1.0) and r.absolute_b_j == pytest.approx(10.0 + 2.0 * 2.0)
    assert r.ratio_absolute == pytest.approx(10.0 / 14.0) and r.ratio_net == pytest.approx(0.8)
    assert r.entry_to_settled_net_a_j == pytest.approx(3.0) and r.entry_to_settled_net_b_j == pytest.approx(4.0)
    assert r.settled_pct_a == pytest.approx(200 / 3) and r.settled_b_s == pytest.approx(2.0)


def test_refuses_campaigns_that_differ_or_share_nothing(tmp_path):
    a = _doc("min_energy", [_row(0, True, 8.0, 100)])
    with pytest.raises(RatioInputError, match="campaign"):
        compare_condition(a, _doc("minjerk", [_row(0, True, 9.0, 100)], seed=8), 1.0)
    with pytest.raises(RatioInputError, match="none in common"):
        compare_condition(a, _doc("minjerk", [_row(0, False, 9.0, 100)]), 1.0)
    for name, doc in (("a", a), ("b", _doc("minjerk", [_row(0, True, 9.0, 100)], condition="delay"))):
        (tmp_path / name / "conditions").mkdir(parents=True)
        (tmp_path / name / "conditions" / f"{doc['condition']}.json").write_text(json.dumps(doc))
    with pytest.raises(RatioInputError, match="conditions"):
        compare_campaigns(tmp_path / "a", tmp_path / "b", 1.0)


def test_cli_writes_and_does_not_overwrite(tmp_path, capsys):
    for name, doc in (("a", _doc("min_energy", [_row(0, True, 8.0, 100)])),
                      ("b", _doc("minjerk", [_row(0, True, 10.0, 100)]))):
        (tmp_path / name / "conditions").mkdir(parents=True)
        (tmp_path / name / "conditions" / "nominal.json").write_text(json.dumps(doc))
    out = tmp_path / "ratio.json"
    assert main([str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(out)]) == 0
    got = json.loads(out.read_text())
    assert got["controllers"] == ["min_energy", "minjerk"] and 3.0 < got["baseline_w"] < 3.6  # the shipped 3.30 W
    assert got["conditions"][0]["ratio_net"] == pytest.approx(0.8)
    assert "| nominal | 1 |" in capsys.readouterr().out
    before = out.read_text()
    assert main([str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(out)]) == 2 and out.read_text() == before


def _svc_row(i, a_j, b_j, plan_j, pred_j, a_s=1.0, b_s=1.2, motion_a_s=0.7, motion_b_s=0.8, ok=True):
    return {"index": i, "admitted": True, "plan": {"energy_j": plan_j},
            "admission": {"predicted_minjerk": {"energy": {"absolute_j": pred_j}}},
            "default": {"status": "succeeded", "energy_abs_j": a_j, "settled_s": a_s,
                        "duration": {"planned_motion_s": motion_a_s}},
            "minjerk": {"status": "succeeded" if ok else "failed", "energy_abs_j": b_j, "settled_s": b_s,
                        "duration": {"planned_motion_s": motion_b_s}}}


def test_service_split_at_the_motion_s_end(tmp_path, capsys):
    doc = {"rows": [_svc_row(0, 10.0, 14.0, 8.0, 11.0), _svc_row(1, 6.0, 8.0, 5.0, 6.0, a_s=0.9),
                    _svc_row(2, 1.0, 99.0, 1.0, 99.0, ok=False), {"index": 3, "admitted": False}]}
    from analysis.controller_ratio import service_split

    s = service_split(doc)
    assert s.n_both_settled == 2
    assert s.default_motion_j == pytest.approx(6.5) and s.minjerk_motion_j == pytest.approx(8.5)
    assert s.default_after_motion_j == pytest.approx(1.5) and s.minjerk_after_motion_j == pytest.approx(2.5)
    assert s.default_after_motion_s == pytest.approx(0.25) and s.minjerk_after_motion_s == pytest.approx(0.4)
    assert s.ratio_settled == pytest.approx(8.0 / 11.0) and s.ratio_motion == pytest.approx(6.5 / 8.5)
    with pytest.raises(RatioInputError, match="none"):
        service_split({"rows": doc["rows"][2:]})
    f = tmp_path / "svc.json"
    f.write_text(json.dumps(doc))
    assert main([str(f), "--service"]) == 0 and '"n_both_settled": 2' in capsys.readouterr().out
