"""Identification of eq:power (power/identify.py and the modules it fits with) on synthetic trials with known parameters.

How much data is needed (1 Hz power, 1 W noise, the paper's 27-parameter model with a_i
fixed): the copper terms b_i of the shoulders/elbow come out within ~1 % from half an
hour of data, but the velocity terms (wrist d_i, the larger e_ij) contribute only a few W
each and need ~14 h of training windows (SE <= 1.3 %) to be inside 5 % with a margin of
~4 standard errors; the recovery test uses that much (20 h in 120 trials, 30 % held out).
"""

import numpy as np
import pytest

from power import PowerModel, load_power_params
from power.identify import identify
from power.identify_errors import IdentificationError, InvalidPairs, NotEnoughData, RankDeficient, TooFewTrials, TrialDataError
from power.regressor import PAPER_PAIRS, build_regressor, parse_pairs, regressor_names, resolve_pairs, window_average
from power.synthetic import synthesize_trials
from power.trial_data import TrialData, load_npz_trials, save_npz_trial, window_trial
from power.model import load_power_params as load_params_file

PAPER = load_power_params()
#: The dominant terms of tab:energy_params: copper loss of shoulders/elbow, viscous
#: friction of the wrists, the pair terms >= 0.8 W s^2/rad^2.
DOMINANT = ("b[0]", "b[1]", "b[2]", "b[3]", "d[4]", "d[5]", "d[6]", "e[0,3]", "e[1,3]", "e[2,6]")


def true_value(name: str) -> float:
    k, idx = name[0], [int(v) for v in name[2:-1].split(",")]
    return float(PAPER.e[idx[0], idx[1]] if k == "e" else getattr(PAPER, k)[idx[0]])


@pytest.fixture(scope="module")
def tau0(arm):
    return arm.tau0_nm()


@pytest.fixture(scope="module")
def long_fit(tau0):
    # G1 rate: 1 Hz power windows, 1 W noise; 10 Hz joint samples suffice for the averages
    trials = synthesize_trials(PAPER, tau0, 120, np.random.default_rng(0), noise_w=1.0, power_rate_hz=1.0,
                               duration_s=600.0, sample_rate_hz=10.0, motion="sines")
    return identify(trials, tau0, pairs="paper", fix_a=1.0, holdout_fraction=0.3, seed=0)


@pytest.fixture(scope="module")
def short_trials(tau0):
    # half an hour at the G1 rate, 100 Hz samples, reaches and oscillations
    return synthesize_trials(PAPER, tau0, 6, np.random.default_rng(3), noise_w=1.0, power_rate_hz=1.0,
                             duration_s=300.0, motion="mixed")


def test_recovers_paper_parameters_at_g1_rate(long_fit):
    r = long_fit
    errors = {n: (r.value(n) - true_value(n)) / true_value(n) for n in DOMINANT}
    assert max(abs(e) for e in errors.values()) < 0.05, errors
    assert r.r2 > 0.95 and r.holdout_r2 > 0.95
    assert 0.9 < r.rmse_w < 1.1  # the noise level: the model is exact
    assert set(r.train_trial_ids).isdisjoint(r.holdout_trial_ids) and len(r.holdout_trial_ids) == 36
    assert r.n_windows == 84 * 600 and r.n_holdout_windows == 36 * 600
    # standard errors are honest: every parameter within 5 SE of the truth
    z = [(r.value(n) - true_value(n)) / s for n, s in zip(r.names, r.std_errors)]
    assert np.max(np.abs(z)) < 5.0
    assert r.value("a[3]") == 1.0 and "a[3]" not in r.names


def test_short_session_fits_a_and_copper_terms(tau0, short_trials):
    r = identify(short_trials, tau0, pairs="paper", holdout_fraction=0.3, seed=1)
    assert len(r.names) == 34 and r.fix_a is None
    assert r.r2 > 0.95 and r.holdout_r2 > 0.95
    for n in ("b[0]", "b[1]", "b[3]"):
        assert r.value(n) == pytest.approx(true_value(n), rel=0.05)
    z = [(r.value(n) - true_value(n)) / s for n, s in zip(r.names, r.std_errors)]
    assert np.max(np.abs(z)) < 5.0


def test_regressor_reproduces_power_model(tau0):
    rng = np.random.default_rng(0)
    tau, dq = rng.normal(0, 5, (50, 7)), rng.normal(0, 1.5, (50, 7))
    for pairs in ("paper", "all"):
        Phi, names = build_regressor(tau, dq, tau0, pairs)
        pr = resolve_pairs(pairs, 7)
        theta = np.array([true_value(n) for n in names])
        assert names == regressor_names(7, pr) and Phi.shape == (50, 28 + len(pr))
        np.testing.assert_allclose(Phi @ theta, PowerModel(PAPER, tau0).power_w(tau, dq), rtol=1e-12, atol=1e-9)


def test_window_average_convention():
    t = np.arange(0.0, 3.0, 0.5)  # 0, 0.5, ..., 2.5
    Phi = np.arange(6.0)[:, None]
    # window (tp - 1, tp]: tp = 1 -> rows t = 0.5, 1.0; tp = 2 -> 1.5, 2.0; tp = 2.5 -> 2.0, 2.5
    Phi_w, keep = window_average(t, Phi, np.array([1.0, 2.0, 2.5, 10.0]), 1.0)
    np.testing.assert_array_equal(keep, [True, True, True, False])  # 10 s: no rows
    np.testing.assert_allclose(Phi_w[:, 0], [1.5, 3.5, 4.5])
    # a window reaching before the first row is partial: dropped unless require_full=False
    # (one missing row at an end is tolerated: tp = 0.5 lacks only t = -0.5)
    Phi_w, keep = window_average(t, Phi, np.array([0.2, 0.5]), 1.0)
    np.testing.assert_array_equal(keep, [False, True])
    Phi_w, keep = window_average(t, Phi, np.array([0.2]), 1.0, require_full=False)
    assert keep[0] and Phi_w[0, 0] == 0.0


def test_parameter_file_round_trip(long_fit, tmp_path):
    joints = PAPER.joint_order
    p = long_fit.to_params(joints, name="synthetic-fit", meta={"source": "test", "flag": True})
    path = tmp_path / "fit.toml"
    path.write_text(p.to_toml())
    q = load_params_file(path)
    for k in "abcde":
        np.testing.assert_allclose(getattr(q, k), getattr(p, k), rtol=1e-5, atol=1e-9)
    np.testing.assert_array_equal(q.a, 1.0)
    assert q.joint_order == joints and q.name == "synthetic-fit"
    assert q.meta["r2"] == pytest.approx(long_fit.r2, abs=1e-6)
    assert q.meta["holdout_r2"] == pytest.approx(long_fit.holdout_r2, abs=1e-6)
    assert q.meta["n_windows"] == long_fit.n_windows and q.meta["n_trials"] == 120
    assert q.meta["rmse_w"] == pytest.approx(long_fit.rmse_w, abs=1e-6) and q.meta["flag"] == "True"
    # pairs not fitted are 0; the fitted ones are where the paper has them
    mask = np.zeros((7, 7), dtype=bool)
    mask[tuple(np.array(PAPER_PAIRS).T)] = True
    assert np.all(q.e[~mask] == 0.0) and np.all(q.e[mask] != 0.0)


def test_too_few_windows(tau0):
    trials = synthesize_trials(PAPER, tau0, 3, np.random.default_rng(0), duration_s=20.0)
    with pytest.raises(NotEnoughData) as exc:
        identify(trials, tau0, holdout_fraction=0.3)
    assert exc.value.windows == 2 * 20 and exc.value.parameters == 34 and exc.value.required == 5 * 34


def test_joint_that_never_moves(tau0):
    trials = synthesize_trials(PAPER, tau0, 4, np.random.default_rng(0), duration_s=120.0, still_joints=(6,))
    with pytest.raises(RankDeficient) as exc:
        identify(trials, tau0, fix_a=1.0, holdout_fraction=0.25)
    low = set(exc.value.columns_without_excitation)
    assert {"b[6]", "c[6]", "d[6]", "e[0,6]", "e[1,6]", "e[2,6]"} <= low
    assert not any(n.endswith("[0]") for n in low) and exc.value.parameters == 27


def test_collinear_joints(tau0):
    # two joints moving identically: their |dq| columns coincide
    base = synthesize_trials(PAPER, tau0, 3, np.random.default_rng(1), duration_s=120.0)
    trials = []
    for tr in base:
        dq = tr.dq_rad_s.copy()
        dq[:, 5] = dq[:, 4]
        trials.append(TrialData(tr.trial_id, tr.t_s, tr.tau_nm, dq, tr.t_power_s, tr.power_w, tr.window_s))
    with pytest.raises(RankDeficient) as exc:
        identify(trials, tau0, fix_a=1.0, holdout_fraction=0.0)
    assert exc.value.rank < exc.value.parameters
    assert {"c[4]", "c[5]"} <= set(exc.value.collinear_columns) or {"d[4]", "d[5]"} <= set(exc.value.collinear_columns)


def test_one_trial_with_holdout(tau0):
    trials = synthesize_trials(PAPER, tau0, 1, np.random.default_rng(0), duration_s=300.0)
    with pytest.raises(TooFewTrials) as exc:
        identify(trials, tau0, holdout_fraction=0.3)
    assert (exc.value.n, exc.value.required) == (1, 2)
    r = identify(trials, tau0, fix_a=1.0, holdout_fraction=0.0)
    assert r.holdout_r2 is None and r.n_holdout_windows == 0 and "holdout_r2" not in r.to_params().meta


def test_nnls_is_nonnegative(tau0, short_trials):
    ols = identify(short_trials, tau0, fix_a=1.0, seed=1)
    nn = identify(short_trials, tau0, fix_a=1.0, seed=1, nonneg=True)
    assert np.any(ols.values < 0)  # the zeros of tab:energy_params come out slightly negative in OLS
    assert np.all(nn.values >= 0.0) and nn.method == "nnls"
    assert np.all(np.isnan(nn.std_errors[nn.at_bound])) and np.all(np.isfinite(nn.std_errors[~nn.at_bound]))
    assert nn.at_bound.any() and nn.r2 > 0.95 and nn.r2 <= ols.r2 + 1e-12
    p = nn.to_params(PAPER.joint_order)
    assert all(np.all(getattr(p, k) >= 0) for k in "bcde")


def test_ridge_shrinks_scaled_parameters(tau0, short_trials):
    r0 = identify(short_trials, tau0, fix_a=1.0, holdout_fraction=0.0)
    r1 = identify(short_trials, tau0, fix_a=1.0, holdout_fraction=0.0, ridge=1e-2)
    # the penalty acts on each term's RMS power s_k theta_k [W]
    Phi = np.vstack([window_trial(tr, tau0, "paper").Phi for tr in short_trials])[:, 7:]
    s = np.sqrt(np.mean(Phi**2, axis=0))
    assert np.linalg.norm(s * r1.values) < np.linalg.norm(s * r0.values) and r1.r2 < r0.r2
    assert np.all(np.isfinite(r1.std_errors)) and r1.stats_meta()["ridge"] == 1e-2


def test_pairs_and_malformed_trials(tau0):
    assert parse_pairs("0-3, 1-3") == ((0, 3), (1, 3)) and parse_pairs("paper") == "paper" and parse_pairs("none") == ()
    assert resolve_pairs([(3, 0)], 7) == ((0, 3),) and len(resolve_pairs("all", 7)) == 21
    for bad in ([(3, 3)], [(0, 3), (3, 0)], [(0, 7)]):
        with pytest.raises(InvalidPairs):
            resolve_pairs(bad, 7)
    with pytest.raises(InvalidPairs):
        resolve_pairs("paper", 5)
    with pytest.raises(InvalidPairs):
        parse_pairs("0:3")
    t = np.arange(100) * 0.01
    bad = TrialData("x", t, np.zeros((100, 7)), np.zeros((99, 7)), np.array([1.0]), np.array([1.0]), 1.0)
    with pytest.raises(TrialDataError, match="'x'"):
        identify([bad], tau0, holdout_fraction=0.0)
    nan = TrialData("y", t, np.zeros((100, 7)), np.zeros((100, 7)), np.array([1.0]), np.array([np.nan]), 1.0)
    with pytest.raises(TrialDataError, match="non-finite"):
        nan.validate()
    assert issubclass(RankDeficient, IdentificationError) and issubclass(IdentificationError, ValueError)


def test_npz_files_and_cli(tmp_path, capsys):
    from cli.main import main

    trials_dir, out = tmp_path / "trials", tmp_path / "fit.toml"
    assert main(["power", "synth", "--out", str(trials_dir), "--trials", "6", "--duration-s", "300"]) == 0
    loaded = load_npz_trials(trials_dir)
    assert [tr.trial_id for tr in loaded] == [f"synth-{k:03d}" for k in range(6)] and loaded[0].window_s == 1.0
    assert main(["power", "identify", str(trials_dir), "--fix-a", "--pairs", "0-3,1-3,2-6", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "hold-out R^2" in text and "e[2,6]" in text and "±" in text
    p = load_params_file(out)
    assert p.meta["n_trials"] == 6 and np.count_nonzero(p.e) == 3 and np.all(p.a == 1.0)
    # refuses to overwrite, and degenerate input is a clean error (exit 2), not a traceback
    assert main(["power", "identify", str(trials_dir), "--out", str(out)]) == 2
    one = tmp_path / "one"
    one.mkdir()
    save_npz_trial(loaded[0], one / "t.npz")
    assert main(["power", "identify", str(one), "--out", str(tmp_path / "x.toml")]) == 2
    assert "needs at least 2" in capsys.readouterr().err
