"""The power model of eq:power term by term against hand-computed values."""

import sys

import numpy as np
import pytest

from power import PowerModel, PowerParams, PowerParamsError, load_power_params


def _params():
    e = np.zeros((3, 3))
    e[0, 2] = 0.5
    return PowerParams(a=np.array([1.0, 0.9, 1.1]), b=np.array([0.4, 0.0, 0.2]), c=np.array([0.0, 1.0, 0.3]),
                       d=np.array([0.6, 0.0, 1.5]), e=e, joint_order=("j0", "j1", "j2"))


def test_terms_by_hand():
    pm = PowerModel(_params(), tau0_nm=np.array([2.0, 0.0, -1.0]))
    tau = np.array([[3.0, -1.0, 0.5], [0.0, 2.0, -2.0]])
    dq = np.array([[1.0, -2.0, 0.5], [-0.5, 0.0, 2.0]])
    t = pm.terms(tau, dq)
    # step 0 by hand
    np.testing.assert_allclose(t.mechanical_w[0], [1.0 * 3 * 1, 0.9 * -1 * -2, 1.1 * 0.5 * 0.5])
    np.testing.assert_allclose(t.copper_w[0], [0.4 * (9 - 4), 0.0, 0.2 * (0.25 - 1)])
    np.testing.assert_allclose(t.coulomb_w[0], [0.0, 1.0 * 2, 0.3 * 0.5])
    np.testing.assert_allclose(t.viscous_w[0], [0.6 * 1, 0.0, 1.5 * 0.25])
    assert t.interaction_w[0] == pytest.approx(0.5 * 1.0 * 0.5)
    np.testing.assert_allclose(t.interaction_per_joint_w[0], [0.125, 0.0, 0.125])
    # step 1
    assert t.interaction_w[1] == pytest.approx(0.5 * 0.5 * 2.0)
    total1 = (-0.5 * 0.0 * 1.0 + 0.9 * 2 * 0 + 1.1 * -2 * 2) + (0.4 * (0 - 4) + 0.2 * (4 - 1)) \
        + (0.3 * 2) + (0.6 * 0.25 + 1.5 * 4) + 0.5
    assert t.total_w[1] == pytest.approx(total1)
    # per-joint attribution adds up to the total
    np.testing.assert_allclose(t.per_joint_w.sum(axis=1), t.total_w)


def test_energy_integration_and_breakdown():
    pm = PowerModel(_params(), tau0_nm=np.zeros(3))
    tau = np.ones((100, 3))
    dq = np.full((100, 3), 0.5)
    e = pm.energy(tau, dq, dt_s=0.01)
    assert e.duration_s == pytest.approx(1.0)
    assert e.total_j == pytest.approx(pm.power_w(tau, dq).sum() * 0.01)
    assert sum(e.by_term_j.values()) == pytest.approx(e.total_j)
    assert e.per_joint_j.sum() == pytest.approx(e.total_j)
    assert e.mean_power_w == pytest.approx(e.total_j)


def test_zero_motion_at_baseline_costs_nothing():
    p = load_power_params()
    tau0 = np.array([-2.1, 0.2, 0.0, -1.9, 0.0, -0.4, 0.0])
    pm = PowerModel(p, tau0)
    np.testing.assert_allclose(pm.power_w(np.tile(tau0, (5, 1)), np.zeros((5, 7))), 0.0, atol=1e-12)


def test_shipped_parameters_are_table_ii():
    p = load_power_params()
    np.testing.assert_allclose(p.b, [0.4184, 0.3563, 0.2799, 0.3942, 0.0, 0.3768, 0.0])
    np.testing.assert_allclose(p.c, [0.0, 1.2767, 0.0, 0.0324, 0.0, 0.3464, 0.0])
    np.testing.assert_allclose(p.d, [0.6467, 0.0, 0.2749, 0.0, 1.0282, 1.2004, 1.7848])
    assert p.e[0, 3] == 0.909 and p.e[1, 3] == 1.105 and p.e[0, 6] == 0.437
    assert p.e[1, 6] == 0.511 and p.e[2, 6] == 0.861 and p.e[2, 3] == 0.405
    assert np.count_nonzero(p.e) == 6  # unlisted pairs are 0
    assert np.all(np.tril(p.e) == 0)


def test_toml_round_trip(tmp_path):
    p = load_power_params()
    path = tmp_path / "p.toml"
    path.write_text(p.to_toml())
    q = load_power_params(path)
    for k in "abcde":
        np.testing.assert_allclose(getattr(q, k), getattr(p, k))
    assert q.joint_order == p.joint_order


@pytest.mark.parametrize("text,reason", [
    ("not toml [", "TOML"),
    ("[meta]\n", "per_joint"),
    ("[per_joint]\na=[1]\nb=[1]\nc=[1]\nd=[1,2]\n", "length"),
    ("[per_joint]\na=[1,1]\nb=[1,1]\nc=[1,1]\nd=[1,1]\n[[interaction]]\ni=1\nj=0\ne=1\n", "interaction"),
])
def test_bad_parameter_files(tmp_path, text, reason):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(PowerParamsError, match=reason):
        load_power_params(path)


def test_shape_errors():
    pm = PowerModel(_params(), np.zeros(3))
    with pytest.raises(ValueError):
        pm.terms(np.zeros((2, 3)), np.zeros((2, 4)))
    with pytest.raises(ValueError):
        pm.energy(np.zeros((2, 3)), np.zeros((2, 3)), dt_s=0.0)
    with pytest.raises(ValueError):
        PowerModel(_params(), np.zeros(2))


def test_power_imports_neither_torch_nor_fastapi():
    import subprocess

    code = "import power, sys; bad=[m for m in ('torch','fastapi') if m in sys.modules]; sys.exit(1 if bad else 0)"
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


def test_energy_metrics_absolute_is_eq_power_without_the_baseline_and_battery_adds_standby():
    """power.metrics: the absolute energy equals eq:power's terms integrated without the
    tau0 subtraction (computed here term by term), the battery energy adds the standby
    power x duration; bad inputs are refused with the field."""
    import pytest

    from arm import load_arm_model
    from policy_runtime.energy import build_power_model
    from power.metrics import EnergyMetricError, energy_metrics

    arm = load_arm_model()
    pm = build_power_model(arm)
    p = pm.params
    rng = np.random.default_rng(3)
    tau, dq, dt = rng.normal(0, 3, (250, 7)), rng.normal(0, 1, (250, 7)), 0.01
    net = float(pm.terms(tau, dq).total_w.sum() * dt)
    adq = np.abs(dq)
    inter = np.array([sum(p.e[i, j] * a[i] * a[j] for i in range(7) for j in range(7) if i < j) for a in adq])
    absolute = float(((p.a * tau * dq + p.b * tau**2 + p.c * adq + p.d * dq**2).sum(axis=1) + inter).sum() * dt)
    m = energy_metrics(net, 250 * dt, pm.baseline_w, standby_w=40.0)
    assert m.absolute_j == pytest.approx(absolute, rel=1e-12, abs=1e-9)
    assert m.battery_j == pytest.approx(absolute + 40.0 * 2.5)
    assert m.net_j == net and m.to_dict()["standby_w"] == 40.0
    for bad in ({"duration_s": -1.0}, {"standby_w": -1.0}, {"net_j": float("nan")}):
        kw = {"net_j": net, "duration_s": 2.5, "baseline_w": pm.baseline_w, **bad}
        with pytest.raises(EnergyMetricError, match=next(iter(bad))):
            energy_metrics(**kw)


def test_the_eval_table_carries_the_absolute_and_battery_energy():
    """``g1reach eval``'s metrics: per episode absolute = net + baseline x duration, so the
    means differ by baseline x mean duration; battery = absolute at 0 W standby."""
    from policy_runtime.energy import build_power_model
    from training.evaluation import evaluate

    from arm import load_arm_model

    m = evaluate("minjerk", 20, 7, progress=False)
    baseline = build_power_model(load_arm_model()).baseline_w
    assert m["energy_absolute_j"]["mean"] == pytest.approx(m["energy_j"]["mean"] + baseline * m["duration_s"]["mean"])
    assert m["energy_battery_j"]["mean"] == m["energy_absolute_j"]["mean"] and m["standby_w"] == 0.0


def test_metric_power_integrates_to_the_metric_energies():
    from power.metrics import EnergyMetricError, energy_metrics, metric_power_w

    net_w, dt_s, steps, baseline_w, standby_w = np.array([4.0, -1.0, 2.5]), 0.01, 150, 3.3, 12.0
    e = energy_metrics(float(net_w.sum() * dt_s * steps), 3 * steps * dt_s, baseline_w, standby_w)
    for metric, expected in (("net", e.net_j), ("absolute", e.absolute_j), ("battery", e.battery_j)):
        got = float(metric_power_w(metric, net_w, baseline_w, standby_w).sum() * dt_s * steps)
        assert got == pytest.approx(expected, rel=1e-12)
    with pytest.raises(EnergyMetricError):
        metric_power_w("joules", net_w, baseline_w)
