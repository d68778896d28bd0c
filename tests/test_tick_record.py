"""The tick's fixed-size row: a TickRecord survives row form, the loop's rows carry what the
tick did, the trace is what the outcome reports, and a sink gets the row it must copy."""

from __future__ import annotations

import numpy as np

from arm import load_arm_model
from arm.ik import solve_ik
from policy_runtime.driver import SimulatedSession, run_reach
from policy_runtime.controllers import MinJerkController, ReachTarget
from policy_runtime.energy import build_power_model
from policy_runtime.loop import ControlLoop, LoopConfig, SimulatedClock
from policy_runtime.tick_record import TICK_DTYPE, TickRecord
from safety.pipeline import FaultLatch, SafetyPipeline
from sim_backend.kinematic import KinematicBackend
from tests.telemetry_helpers import synthetic_record

ARM = load_arm_model()
POWER = build_power_model(ARM)


def test_a_record_survives_its_row():
    rec = synthetic_record(ARM, 17)
    back = TickRecord.from_row(rec.to_row()[0])
    for name in ("q_rad", "dq_rad_s", "tau_nm", "q_target_rad", "kp_nm_per_rad", "tau_ff_nm", "clamped", "p_ee_m"):
        np.testing.assert_array_equal(getattr(back, name), getattr(rec, name))
    np.testing.assert_allclose(back.quat_ee_wxyz, rec.quat_ee_wxyz, atol=1e-12)
    np.testing.assert_allclose(back.observation, rec.observation, atol=1e-6)  # float32 in the row
    np.testing.assert_allclose(back.action, rec.action, atol=1e-6)
    assert back.tick == rec.tick and back.power_terms_w == rec.power_terms_w and back.energy_j == rec.energy_j


def test_the_loop_hands_its_row_and_the_trace_is_the_outcome():
    """A reach on the kinematic arm: the sink sees one row per tick (copied here, since the
    loop reuses it), equal to the trace row; the outcome's energy is the power model over
    the trace; the progress ticks carry the energy so far."""
    be = KinematicBackend(ARM)
    q0 = ARM.q_centre_rad
    be.reset(q0)
    p, R = ARM.fk(q0 + np.array([0.4, 0.2, -0.2, 0.3, 0.1, 0.0, 0.0]))
    sol = solve_ik(ARM, p, R, q_init_rad=q0)
    rows = []
    loop = ControlLoop(be, ARM, SafetyPipeline.for_arm(ARM), FaultLatch(), POWER, LoopConfig(), SimulatedClock(),
                       sink=lambda r: rows.append(np.array(r, dtype=TICK_DTYPE)))
    out = run_reach(loop, MinJerkController(2.5, 0.01), ReachTarget(p, R, sol.q_rad))
    assert out.status == "succeeded" and len(rows) == out.ticks
    rows = np.array(rows)
    assert list(rows["tick"]) == list(range(out.ticks))
    np.testing.assert_array_equal(out.trace["q"], rows["q_rad"])
    np.testing.assert_array_equal(out.trace["tau"], rows["tau_nm"])
    terms = POWER.terms(rows["tau_nm"], rows["dq_rad_s"])
    assert abs(out.energy_j - terms.total_w.sum() * 0.01) < 1e-9
    for name, v in terms.by_term_w().items():
        assert abs(out.energy_terms_j[name] - v.sum() * 0.01) < 1e-9
    progress = rows[rows["tick"] % 10 == 0]
    cum = np.cumsum(terms.total_w) * 0.01
    np.testing.assert_allclose(progress["energy_j"], cum[progress["tick"]], atol=1e-9)
    assert np.isnan(rows[rows["tick"] % 10 != 0]["energy_j"]).all()
    np.testing.assert_allclose(rows["p_ee_m"][-1], ARM.fk(rows["q_rad"][-1])[0], atol=1e-12)
