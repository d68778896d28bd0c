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
