"""analysis.learning_curve: a run's evaluations read, drawn beside the paper's result, and
committed outputs never overwritten by default."""

import json

import pytest

from analysis.learning_curve import CurveError, main, read_curve

HEADER = ("steps,wall_clock_s,success_rate,energy_success_j,energy_absolute_success_j,energy_all_j,"
          "final_position_error_m,final_orientation_error_rad,duration_s\n")


def _run(tmp_path, name, rows):
    d = tmp_path / name
    d.mkdir()
    (d / "progress.csv").write_text(HEADER + "".join(rows))
    return d


def test_curves_are_read_drawn_and_not_overwritten(tmp_path):
    a = _run(tmp_path, "gs4", ["100000,10,0.0,inf,inf,50,0.2,1.5,3.0\n", "200000,20,0.25,40.5,45.0,48,0.05,0.3,2.0\n"])
    b = _run(tmp_path, "gs1", ["100000,12,0.1,30.0,33.0,45,0.1,0.9,2.5\n"])
    c = read_curve(a)
    assert c.steps == [100000, 200000] and c.success == [0.0, 0.25]
    assert c.energy_success_j[0] != c.energy_success_j[0] and c.energy_success_j[1] == 40.5  # no success: NaN
    out = tmp_path / "res" / "curve"
    assert main([str(a), str(b), "--label", "SAC gs4", "--out", str(out)]) == 0
    doc = json.loads(out.with_suffix(".json").read_text())
    assert [r["label"] for r in doc["runs"]] == ["SAC gs4", "gs1"]
    assert doc["runs"][0]["energy_success_j"] == [None, 40.5] and doc["paper"]["success"] == 0.699
    assert out.with_suffix(".png").stat().st_size > 10_000
    before = out.with_suffix(".json").read_bytes()
    assert main([str(b), "--out", str(out)]) == 2  # committed results stay
    assert out.with_suffix(".json").read_bytes() == before
    assert main([str(b), "--out", str(out), "--force"]) == 0


def test_a_folder_without_evaluations_is_a_clear_error(tmp_path):
    with pytest.raises(CurveError, match="no progress.csv"):
        read_curve(tmp_path)
    assert main([str(tmp_path), "--out", str(tmp_path / "x")]) == 2


def test_a_committed_progress_csv_is_read_like_its_run(tmp_path):
    run = _run(tmp_path, "gs1", ["100000,12,0.1,30.0,33.0,45,0.1,0.9,2.5\n", "150000,18,0.2,31.0,34.0,44,0.09,0.8,2.4\n"])
    copy = tmp_path / "paper21_gs1_progress.csv"
    copy.write_text((run / "progress.csv").read_text())
    c, r = read_curve(copy), read_curve(run)
    assert (c.steps, c.success, c.energy_success_j) == (r.steps, r.success, r.energy_success_j)
    assert c.label == "paper21_gs1_progress" and r.label == "gs1"


def test_the_temperature_is_read_across_resumes_from_the_runs_tensorboard_events(tmp_path):
    """Two event files, as a run stopped at 300 steps and resumed from its checkpoint at 200:
    the resumed process's values replace the first one's from 200 on."""
    from torch.utils.tensorboard import SummaryWriter

    run = _run(tmp_path, "gs4", ["100000,10,0.0,inf,inf,50,0.2,1.5,3.0\n"])
    tb = run / "tb"
    for name, steps, value in (("1797811486.a", range(0, 301, 50), 0.01), ("1797899999.b", range(200, 401, 50), 0.1)):
        w = SummaryWriter(str(tmp_path / name))
        for k in steps:
            w.add_scalar("train/ent_coef", value * (1 + k / 1000), k)
        w.close()
        (f,) = (tmp_path / name).glob("events.out.tfevents.*")
        tb.mkdir(exist_ok=True)
        f.rename(tb / f"events.out.tfevents.{name}")
    c = read_curve(run)
    assert c.ent_coef_steps == [0, 50, 100, 150, 200, 250, 300, 350, 400]
    assert c.ent_coef[:4] == pytest.approx([0.01 * (1 + k / 1000) for k in (0, 50, 100, 150)])
    assert c.ent_coef[4:] == pytest.approx([0.1 * (1 + k / 1000) for k in (200, 250, 300, 350, 400)])
    out = tmp_path / "curve"
    assert main([str(run), "--out", str(out)]) == 0
    assert json.loads(out.with_suffix(".json").read_text())["runs"][0]["ent_coef_steps"][-1] == 400


def test_the_step_axis_covers_a_run_past_the_papers_steps_from_where_asked(tmp_path):
    from analysis.learning_curve import PAPER_SAC_STEPS, plot_curves

    short = read_curve(_run(tmp_path, "a", ["100000,12,0.1,30.0,33.0,45,0.1,0.9,2.5\n"]))
    fork = read_curve(_run(tmp_path, "b", ["5100000,12,0.3,30.0,33.0,45,0.1,0.9,2.5\n",
                                           "5500000,18,0.3,31.0,34.0,44,0.09,0.8,2.4\n"]))
    lo, hi = plot_curves([short], tmp_path / "a.png")
    assert lo == 0 and hi >= PAPER_SAC_STEPS  # the paper's point stays on the axis
    lo, hi = plot_curves([short, fork], tmp_path / "b.png", steps_from=4_000_000)
    assert lo == 4_000_000 and hi >= 5_500_000
