"""``g1reach oracle --settled --max-duration S`` (issue 26): min_energy and min-jerk against
the capped oracle per target and in the summary; a resumed run equals an uninterrupted
one; a checkpoint of another S is refused; an existing --json is never overwritten by default."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from policy_runtime.energy_plan import SETTLE_ALLOWANCE_S
from policy_runtime.oracle.problem import OracleOptions
from training.oracle.settled_cap import CheckpointMismatch, run_settled_cap, strip_timings

#: Few intervals keep a solve at a few seconds in CasADi's virtual machine (no compiler).
OPTIONS = OracleOptions(intervals=8)
S = 3.6


@pytest.fixture(scope="module")
def full(tmp_path_factory):
    path = tmp_path_factory.mktemp("cap") / "a.json"
    out = run_settled_cap(2, 7, S, path, OPTIONS, progress=False)
    return path, out


def test_reports_the_ratio_per_target_and_in_the_summary(full):
    path, out = full
    assert json.loads(path.read_text()) == json.loads(json.dumps(out))
    cfg, s, rows = out["config"], out["summary"], out["targets"]
    assert cfg["max_duration_s"] == S and cfg["plan_cap_s"] == pytest.approx(S - SETTLE_ALLOWANCE_S)
    for r in rows:
        assert r["ratio_min_energy_to_oracle"] == pytest.approx(r["energy_abs_min_energy_j"] / r["energy_abs_oracle_j"])
        assert r["ratio_minjerk_to_oracle"] == pytest.approx(r["energy_abs_minjerk_j"] / r["energy_abs_oracle_j"])
        assert r["energy_abs_oracle_j"] <= r["energy_abs_minjerk_j"] + 1e-9  # never worse than min-jerk
        # the capped motions end within the cap (one 100 Hz step rounds up, one holds the end)
        assert r["duration_oracle_s"] <= cfg["plan_cap_s"] + 0.025
        assert r["duration_min_energy_s"] <= cfg["plan_cap_s"] + 0.025
        assert r["min_energy"]["plan_solve_s"] > 0
        assert (r["min_energy"]["fallback"] is None) == (r["min_energy"]["planned_duration_s"] is not None)
    for key in ("ratio_min_energy_to_oracle", "ratio_minjerk_to_oracle"):
        v = [r[key] for r in rows]
        assert s[key]["n"] == 2
        assert s[key]["mean"] == pytest.approx(np.mean(v)) and s[key]["median"] == pytest.approx(np.median(v))
        assert s[key]["p90"] == pytest.approx(np.percentile(v, 90))
    assert s["oracle_fallbacks_n"] == sum(r["oracle"]["fallback"] is not None for r in rows)
    assert s["min_energy_fallbacks_n"] == sum(r["min_energy"]["fallback"] is not None for r in rows)
    assert s["plan_solve_s"]["n"] == 2


def test_a_resumed_run_gives_the_same_json(full, tmp_path):
    path, out = full
    lines = (path.parent / "a.json.partial.jsonl").read_text().splitlines()
    assert [json.loads(x)["kind"] for x in lines] == ["oracle", "oracle", "plan", "plan"]
    # stopped after the first target's solve, the second's line cut by the kill
    (tmp_path / "b.json.partial.jsonl").write_text(lines[0] + "\n" + lines[1][: len(lines[1]) // 2])
    resumed = run_settled_cap(2, 7, S, tmp_path / "b.json", OPTIONS, progress=False)
    assert strip_timings(json.loads(json.dumps(resumed))) == strip_timings(json.loads(json.dumps(out)))
    # the first target came from the checkpoint: its timings too
    assert resumed["targets"][0]["oracle"]["solve_s"] == out["targets"][0]["oracle"]["solve_s"]


def test_an_existing_json_is_not_overwritten_and_another_cap_is_not_mixed_in(full, tmp_path):
    from cli.main import main

    src, _ = full
    path = tmp_path / "c.json"
    shutil.copy(src, path)
    shutil.copy(str(src) + ".partial.jsonl", str(path) + ".partial.jsonl")
    before = path.read_bytes()
    with pytest.raises(FileExistsError):
        run_settled_cap(2, 7, S, path, OPTIONS, progress=False)
    argv = ["oracle", "--settled", "--max-duration", str(S), "--episodes", "2", "--seed", "7", "--json", str(path),
            "--intervals", "8", "--no-compile"]
    with pytest.raises(SystemExit, match="exists"):
        main(argv)
    with pytest.raises(SystemExit, match="exists"):  # the region + settled campaign refuses it too
        main(["oracle", "--episodes", "2", "--json", str(path), "--no-compile"])
    assert path.read_bytes() == before
    # another S on the same checkpoint: refused, nothing appended
    with pytest.raises(CheckpointMismatch, match="max_duration_s"):
        run_settled_cap(2, 7, 2.0, path, OPTIONS, progress=False, overwrite=True)
    with pytest.raises(SystemExit, match="another run"):
        main(argv[:2] + ["--max-duration", "2.0"] + argv[4:] + ["--overwrite"])
    assert len((tmp_path / "c.json.partial.jsonl").read_text().splitlines()) == 4
    assert path.read_bytes() == before
    # --overwrite: allowed, everything from the checkpoint
    assert main(argv + ["--overwrite"]) == 0
    assert len((tmp_path / "c.json.partial.jsonl").read_text().splitlines()) == 4
    assert strip_timings(json.loads(path.read_text())) == strip_timings(json.loads(before))


def test_another_planner_plans_again_and_keeps_the_oracle_solves(full, tmp_path, monkeypatch):
    import training.oracle.settled_cap as sc

    src, out = full
    path = tmp_path / "e.json"
    shutil.copy(str(src) + ".partial.jsonl", str(path) + ".partial.jsonl")
    monkeypatch.setattr(sc, "_PLANNER_SOURCE", ["another planner"])
    again = run_settled_cap(2, 7, S, path, OPTIONS, progress=False)
    kinds = [json.loads(x)["kind"] for x in (tmp_path / "e.json.partial.jsonl").read_text().splitlines()]
    assert kinds == ["oracle", "oracle", "plan", "plan", "plan", "plan"]  # no oracle solve again
    assert again["config"]["plans_superseded_in_checkpoint"] == 2
    assert again["config"]["planner"]["source_sha256"] == "another planner"
    assert again["targets"][0]["oracle"]["solve_s"] == out["targets"][0]["oracle"]["solve_s"]
    # the same planner code underneath: the same plans
    assert [r["energy_abs_min_energy_j"] for r in again["targets"]] == [r["energy_abs_min_energy_j"]
                                                                         for r in out["targets"]]


def test_max_duration_needs_settled_and_room_for_the_plan(tmp_path):
    from cli.main import main

    with pytest.raises(SystemExit, match="needs --settled"):
        main(["oracle", "--max-duration", "3.0", "--json", str(tmp_path / "d.json"), "--no-compile"])
    with pytest.raises(SystemExit, match="max_duration_s"):
        main(["oracle", "--settled", "--max-duration", "0.35", "--episodes", "1", "--json", str(tmp_path / "d.json"),
              "--no-compile"])
    assert not any(tmp_path.iterdir())
