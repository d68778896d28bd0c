"""The embedded arm model: one file for Pinocchio and MuJoCo, kinematics, dynamics, IK."""

import xml.etree.ElementTree as ET

import mujoco
import numpy as np
import pytest

from arm import JOINT_NAMES, ArmModelError, embedded_model_path, load_arm_model, load_vendor_model
from arm.ik import IKInputError, IKMode, solve_ik
from arm.kinematics import constellation_distance, exp3, log3, matrix_to_quat_wxyz, orientation_error, quat_wxyz_to_matrix
from tests.conftest import random_q

PAPER_LIMITS = [(-3.089, 2.670), (-1.588, 2.252), (-2.618, 2.618), (-1.047, 2.094),
                (-1.972, 1.972), (-1.614, 1.614), (-1.614, 1.614)]


def _mj_rigid():
    m = mujoco.MjModel.from_xml_path(str(embedded_model_path()))
    m.dof_armature[:] = 0.0
    m.dof_damping[:] = 0.0
    m.dof_frictionloss[:] = 0.0
    return m, mujoco.MjData(m)


def test_limits_are_the_papers(arm):
    assert arm.joint_names == JOINT_NAMES
    np.testing.assert_allclose(np.c_[arm.q_min_rad, arm.q_max_rad], PAPER_LIMITS)
    np.testing.assert_allclose(arm.torque_limit_nm, [25, 25, 25, 25, 25, 5, 5])
    np.testing.assert_allclose(arm.dq_max_rad_s, 2.5)


def test_fk_agrees_with_mujoco(arm, rng):
    m, d = _mj_rigid()
    bid = m.body("left_wrist_yaw_link").id
    for q in random_q(arm, rng, 50):
        p, R = arm.fk(q)
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        np.testing.assert_allclose(p, d.xpos[bid], atol=1e-9)
        np.testing.assert_allclose(R, d.xmat[bid].reshape(3, 3), atol=1e-9)


def test_rnea_agrees_with_mujoco_inverse(arm, rng):
    m, d = _mj_rigid()
    for q in random_q(arm, rng, 50):
        dq, ddq = rng.normal(0, 2, 7), rng.normal(0, 20, 7)
        d.qpos[:], d.qvel[:], d.qacc[:] = q, dq, ddq
        mujoco.mj_inverse(m, d)
        np.testing.assert_allclose(arm.rnea(q, dq, ddq), d.qfrc_inverse, atol=1e-8)


def test_armature_kept_out_of_rigid_body_rnea(arm):
    assert np.all(arm.armature_kgm2 > 0)
    assert np.all(arm.model.armature == 0)


def test_jacobian_matches_finite_differences(arm, rng):
    h = 1e-6
    for q in random_q(arm, rng, 10):
        J = arm.jacobian(q)
        p0, R0 = arm.fk(q)
        for i in range(7):
            dq = np.zeros(7)
            dq[i] = h
            p1, R1 = arm.fk(q + dq)
            np.testing.assert_allclose((p1 - p0) / h, J[:3, i], atol=1e-5)
            np.testing.assert_allclose(log3(R1 @ R0.T) / h, J[3:, i], atol=1e-5)


def test_log3_inverts_exp3_and_matches_pinocchio(rng):
    import pinocchio as pin

    w = rng.normal(size=(500, 3))
    w *= (rng.uniform(0, np.pi - 1e-4, 500) / np.linalg.norm(w, axis=1))[:, None]
    w[:5] *= 1e-9  # near identity
    R = exp3(w)
    np.testing.assert_allclose(log3(R), w, atol=1e-8)
    for k in range(0, 500, 25):
        np.testing.assert_allclose(log3(R[k]), pin.log3(R[k]), atol=1e-8)
    # near pi: the angle is right and exp(log(R)) == R
    axis = rng.normal(size=(20, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    Rpi = exp3(axis * (np.pi - 1e-7))
    np.testing.assert_allclose(exp3(log3(Rpi)), Rpi, atol=1e-6)


def test_quaternion_round_trip(rng):
    for w in rng.normal(size=(50, 3)):
        R = exp3(w)
        np.testing.assert_allclose(quat_wxyz_to_matrix(matrix_to_quat_wxyz(R)), R, atol=1e-12)


def test_constellation_zero_at_target_and_grows_under_rotation(arm, rng):
    q = random_q(arm, rng)
    p, R = arm.fk(q)
    assert constellation_distance(p, R, p, R) == 0.0
    for _ in range(10):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angles = np.linspace(0.01, np.pi, 40)
        d = [float(constellation_distance(p, exp3(axis * a) @ R, p, R)) for a in angles]
        assert d[0] > 0
        assert np.all(np.diff(d) > 0), "d_con must grow with the rotation angle"
    # a pure translation adds exactly ||dp||^2
    dp = np.array([0.03, -0.02, 0.01])
    assert constellation_distance(p + dp, R, p, R) == pytest.approx(dp @ dp, rel=1e-12)


def test_orientation_error_frame(arm, rng):
    q = random_q(arm, rng)
    _, R = arm.fk(q)
    w = np.array([0.1, -0.05, 0.02])
    R_target = exp3(w) @ R  # rotate by w in the pelvis frame
    np.testing.assert_allclose(orientation_error(R_target, R), w, atol=1e-12)


def test_ik_finds_known_fk_poses(arm, rng):
    for k, q in enumerate(random_q(arm, rng, 20)):
        p, R = arm.fk(q)
        sol = solve_ik(arm, p, R, seed=k)
        assert sol.converged, sol
        assert sol.position_residual_m < 1e-3 and sol.orientation_residual_rad < 1e-2
        assert sol.check(arm, p, R)
        pos = solve_ik(arm, p, R, mode=IKMode.POSITION, seed=k)
        assert pos.position_residual_m < 1e-3


def test_ik_is_deterministic_and_reports_unreachable(arm):
    p_far = np.array([0.9, 0.5, 0.3])  # ~1 m from the shoulder: beyond the ~0.45 m arm
    a = solve_ik(arm, p_far, mode="position", seed=3)
    b = solve_ik(arm, p_far, mode="position", seed=3)
    np.testing.assert_array_equal(a.q_rad, b.q_rad)
    assert not a.converged and a.position_residual_m > 0.3
    assert a.starts == 31  # initial guess + 30 restarts, no early exit
    assert arm.within_limits(a.q_rad)


def test_ik_abandons_stalled_starts_without_losing_a_solution(arm, rng):
    """Admission's IK (``stall_window``): a start that has stopped improving is dropped for
    the next. A pose that no start meets to 1 mm (envelope target 0 of
    ``sample_envelope_targets(arm, 20, 2026)``: 12.8 mm is the best any start gets) costs a
    sixth of the iterations and ends as close; poses that converge give the same solution."""
    from arm.ik import IKOptions

    stall = IKOptions(stall_window=10)
    p = np.array([0.2654557411316535, -0.07931344552581251, 0.11031935910176287])
    R = np.array([[0.7698291814934088, 0.1903701840232143, 0.6091980173606594],
                  [-0.5591176852830108, -0.25918048378411074, 0.787535961610138],
                  [0.3078156027964765, -0.9468815500686474, -0.09308536305262709]])
    paper = solve_ik(arm, p, R, q_init_rad=arm.q_centre_rad, seed=0)
    fast = solve_ik(arm, p, R, q_init_rad=arm.q_centre_rad, seed=0, options=stall)
    assert not paper.converged and not fast.converged
    assert fast.iterations < paper.iterations / 5  # measured: 860 vs 4650
    assert fast.position_residual_m < paper.position_residual_m + 1e-4  # 12.783 vs 12.782 mm
    for k, q in enumerate(random_q(arm, rng, 10)):
        pk, Rk = arm.fk(q)
        a, b = solve_ik(arm, pk, Rk, seed=k), solve_ik(arm, pk, Rk, seed=k, options=stall)
        assert b.converged == a.converged
        if a.starts == 1:  # converged on the first start: the stall rule never fired
            np.testing.assert_array_equal(a.q_rad, b.q_rad)


@pytest.mark.parametrize("p,R", [([np.nan, 0, 0], None), ([0.1, 0.2], None), ([0.1, 0.2, 0.3], np.ones((3, 3)))])
def test_ik_rejects_bad_input(arm, p, R):
    with pytest.raises(IKInputError):
        solve_ik(arm, np.array(p, dtype=float), R, mode="pose" if R is not None else "position")


def _full_body_mjcf(tmp_path):
    """A 'vendor' model built from the embedded chain plus extra joints: waist hinges, a
    floating base and a two-joint right-arm stub."""
    tree = ET.parse(embedded_model_path())
    root = tree.getroot()
    pelvis = root.find(".//body[@name='pelvis']")
    ET.SubElement(pelvis, "freejoint", {"name": "floating_base_joint"})
    axes = {"waist_yaw_link": "0 0 1", "waist_roll_link": "1 0 0", "torso_link": "0 1 0"}
    for body in root.iter("body"):
        name = body.get("name")
        if name in axes:
            j = ET.Element("joint", {"name": name.replace("_link", "_joint"), "axis": axes[name], "range": "-0.5 0.5"})
            body.insert(1, j)
        if name == "torso_link":
            stub = ET.SubElement(body, "body", {"name": "right_shoulder_pitch_link", "pos": "0 -0.1 0.25"})
            ET.SubElement(stub, "inertial", {"pos": "0 0 0", "mass": "0.7", "diaginertia": "0.001 0.001 0.001"})
            ET.SubElement(stub, "joint", {"name": "right_shoulder_pitch_joint", "axis": "0 1 0", "range": "-3 2.6"})
            stub2 = ET.SubElement(stub, "body", {"name": "right_shoulder_roll_link", "pos": "0 -0.04 0"})
            ET.SubElement(stub2, "inertial", {"pos": "0 0 0", "mass": "0.6", "diaginertia": "0.001 0.001 0.001"})
            ET.SubElement(stub2, "joint", {"name": "right_shoulder_roll_joint", "axis": "1 0 0", "range": "-2 1.5"})
    act = root.find("actuator")
    root.remove(act)
    path = tmp_path / "g1_full.xml"
    tree.write(path)
    return path


def test_vendor_model_reduces_to_the_same_arm(arm, rng, tmp_path):
    path = _full_body_mjcf(tmp_path)
    vendor = load_vendor_model(path)
    assert vendor.model.nq == 7 and vendor.joint_names == JOINT_NAMES
    for q in random_q(arm, rng, 20):
        p0, R0 = arm.fk(q)
        p1, R1 = vendor.fk(q)
        np.testing.assert_allclose(p1, p0, atol=1e-9)
        np.testing.assert_allclose(R1, R0, atol=1e-9)
        dq, ddq = rng.normal(size=7), rng.normal(size=7)
        np.testing.assert_allclose(vendor.rnea(q, dq, ddq), arm.rnea(q, dq, ddq), atol=1e-8)


def test_vendor_model_locks_at_given_values(arm, tmp_path):
    path = _full_body_mjcf(tmp_path)
    tilted = load_vendor_model(path, {"waist_yaw_joint": 0.3})
    p0, _ = arm.fk(np.zeros(7))
    p1, _ = tilted.fk(np.zeros(7))
    assert np.linalg.norm(p1 - p0) > 0.01


def test_loader_errors(tmp_path):
    with pytest.raises(ArmModelError):
        load_arm_model(tmp_path / "missing.xml")
    bad = tmp_path / "bad.xml"
    bad.write_text("<mujoco><worldbody><body name='x'><joint name='j'/></body></worldbody></mujoco>")
    with pytest.raises(ArmModelError):
        load_arm_model(bad)


def test_link_poses_xyzw_are_the_link_poses_as_quaternions(arm, rng):
    """The telemetry's leak-free form (pin.SE3ToXYZQUAT) is the same pose as link_poses."""
    from arm.kinematics import quat_wxyz_to_matrix

    for _ in range(20):
        q = rng.uniform(arm.q_min_rad, arm.q_max_rad)
        full, xyzw = arm.link_poses(q), arm.link_poses_xyzw(q)
        assert full.keys() == xyzw.keys()
        for name, (p, R) in full.items():
            p2, quat = xyzw[name]
            np.testing.assert_allclose(p2, p, atol=1e-12)
            assert abs(np.linalg.norm(quat) - 1.0) < 1e-12
            np.testing.assert_allclose(quat_wxyz_to_matrix(np.r_[quat[3], quat[:3]]), R, atol=1e-12)


def test_joint_friction_is_the_mjcf_s_and_its_slope_matches_central_differences():
    """The Pinocchio model carries the MJCF's joint damping and friction loss (the same file
    MuJoCo simulates); tau_f = D dq + F tanh(dq / s) and its slope by central differences
    (h = 1e-7 rad/s: truncation h^2 |tau_f'''| <= h^2 2 F / s^3 = 1.6e-11 N m s/rad)."""
    arm = load_arm_model()
    m = mujoco.MjModel.from_xml_path(str(embedded_model_path()))
    np.testing.assert_array_equal(arm.joint_damping_nm_s_per_rad, m.dof_damping)
    np.testing.assert_array_equal(arm.joint_friction_nm, m.dof_frictionloss)
    dq = np.array([-1.0, -0.04, -0.001, 0.0, 0.02, 0.3, 2.5])
    tau, slope = arm.friction_torque(dq)
    np.testing.assert_allclose(tau, m.dof_damping * dq + m.dof_frictionloss * np.tanh(dq / 0.05), rtol=0, atol=1e-15)
    assert tau[3] == 0.0 and np.all(np.sign(tau) == np.sign(dq))
    h = 1e-7
    fd = (arm.friction_torque(dq + h)[0] - arm.friction_torque(dq - h)[0]) / (2 * h)
    np.testing.assert_allclose(slope, fd, rtol=1e-6)
    batch, _ = arm.friction_torque(np.stack([dq, -dq]))  # any leading shape
    np.testing.assert_array_equal(batch, np.stack([tau, -tau]))
    with pytest.raises(ArmModelError, match="smoothing"):
        arm.friction_torque(dq, smoothing_rad_s=0.0)
