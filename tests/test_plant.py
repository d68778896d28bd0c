"""The plant specification: the simulated robot differs from the controller's model."""

import math

import mujoco
import numpy as np
import pytest

from sim_backend.mujoco_backend import MujocoBackend
from sim_backend.mujoco_plant import EE_BODY
from sim_backend.plant import PlantSpec, PlantSpecError, Randomization, load_plant
from hw_interface import JointCommand

Q0 = np.array([-0.6, 0.4, 0.1, 0.8, 0.2, 0.1, 0.0])
KP, KD = np.full(7, 50.0), np.full(7, 1.5)


def _subtree_mass_kg(be: MujocoBackend, body: str) -> float:
    b = mujoco.mj_name2id(be.model, mujoco.mjtObj.mjOBJ_BODY, body)
    return float(be.model.body_subtreemass[b])


def test_toml_round_trip_and_errors(tmp_path):
    f = tmp_path / "p.toml"
    f.write_text('payload_kg = 0.3\npayload_com_m = [0.02, 0.0, 0.01]\ncommand_delay_ticks = 1\n'
                 '[randomize]\nseed = 4\nkp_scale = [0.8, 1.2]\npayload_com_radius_m = [0.0, 0.05]\n')
    p = load_plant(f)
    assert p.payload_kg == 0.3 and p.payload_com_m == (0.02, 0.0, 0.01) and p.command_delay_ticks == 1
    assert p.randomize.seed == 4 and p.randomize.ranges["kp_scale"] == (0.8, 1.2)
    assert PlantSpec.from_dict(p.to_dict()) == p
    for text, key in [("payload_kgs = 1", "payload_kgs"), ("kp_scale = -1", "kp_scale"),
                      ("command_delay_ticks = 1.5", "command_delay_ticks"), ("payload_com_m = [1, 2]", "payload_com_m"),
                      ("[randomize]\nkd_scale = [1.2, 0.8]", "randomize.kd_scale"),
                      ("[randomize]\nfoo = [0, 1]", "randomize.foo"), ("q_noise_rad = nan", "q_noise_rad")]:
        f.write_text(text)
        with pytest.raises(PlantSpecError) as e:
            load_plant(f)
        assert e.value.key == key, (text, e.value)
    f.write_text("payload_kg = ")
    with pytest.raises(PlantSpecError):
        load_plant(f)


def test_payload_and_link_masses_change_the_plant_only():
    nominal = MujocoBackend()
    heavy = MujocoBackend(plant=PlantSpec(payload_kg=0.5, payload_com_m=(0.05, 0, 0), link_mass_scale=1.1))
    arm_mass = _subtree_mass_kg(nominal, "left_shoulder_pitch_link")
    assert _subtree_mass_kg(heavy, "left_shoulder_pitch_link") == pytest.approx(1.1 * arm_mass + 0.5, rel=1e-9)
    assert _subtree_mass_kg(heavy, EE_BODY) == pytest.approx(1.1 * _subtree_mass_kg(nominal, EE_BODY) + 0.5, rel=1e-9)
    # static holding torque at the same pose: the payload's moment about the shoulder appears
    for be in (nominal, heavy):
        be.reset(Q0)
        be.data.qacc[:] = 0.0
        mujoco.mj_inverse(be.model, be.data)
    tau_nom, tau_heavy = nominal.data.qfrc_inverse[:7].copy(), heavy.data.qfrc_inverse[:7].copy()
    assert abs(tau_heavy[0] - tau_nom[0]) > 1.0  # > 1 N m more at the shoulder pitch


def test_passive_joint_terms_scale():
    be = MujocoBackend(plant=PlantSpec(damping_scale=3.0, frictionloss_scale=2.0, armature_scale=0.5))
    nom = MujocoBackend()
    np.testing.assert_allclose(be.model.dof_damping, 3.0 * nom.model.dof_damping)
    np.testing.assert_allclose(be.model.dof_frictionloss, 2.0 * nom.model.dof_frictionloss)
    np.testing.assert_allclose(be.model.dof_armature, 0.5 * nom.model.dof_armature)


def _step_response(plant: PlantSpec, ticks: int = 6) -> np.ndarray:
    be = MujocoBackend(plant=plant, q0_rad=Q0)
    be.model.opt.gravity[:] = 0.0  # the hold is then exactly at rest: only the step moves the arm
    hold = JointCommand(Q0, np.zeros(7), KP, KD, np.zeros(7))
    q_step = Q0.copy()
    q_step[3] += 0.2
    out = []
    for k in range(ticks):
        be.write_command(hold if k == 0 else JointCommand(q_step, np.zeros(7), KP, KD, np.zeros(7)))
        out.append(be.true_state()[0][3])
    return np.array(out)


def test_command_delay_shifts_the_response_by_whole_periods():
    base = _step_response(PlantSpec())
    late = _step_response(PlantSpec(command_delay_ticks=2))
    moved = np.abs(base - base[0]) > 1e-3
    assert moved[1] and not np.any(np.abs(late[:3] - late[0]) > 1e-9)
    np.testing.assert_allclose(late[3:], base[1:4], atol=1e-6)


def test_torque_and_driver_gain_scales():
    cmd = JointCommand(Q0 + 0.01, np.zeros(7), KP, KD, np.zeros(7))
    applied = {}
    for name, plant in {"nominal": PlantSpec(), "torque": PlantSpec(torque_scale=0.9),
                        "kp": PlantSpec(kp_scale=0.8, kd_scale=0.8)}.items():
        be = MujocoBackend(plant=plant, q0_rad=Q0, dt_s=0.002)  # one substep: the torque at the commanded state
        be.write_command(cmd)
        applied[name] = be.read_state().tau_nm
    np.testing.assert_allclose(applied["torque"], 0.9 * applied["nominal"], rtol=1e-9)
    np.testing.assert_allclose(applied["kp"], 0.8 * applied["nominal"], rtol=1e-9)  # at rest: kd dq = 0


def test_measurement_noise_leaves_the_plant_alone():
    be = MujocoBackend(plant=PlantSpec(q_noise_rad=0.001, dq_noise_rad_s=0.05), q0_rad=Q0)
    hold = JointCommand(Q0, np.zeros(7), KP, KD, np.zeros(7))
    dq_err, q_err = [], []
    for _ in range(200):
        be.write_command(hold)
        s = be.read_state()
        q, dq = be.true_state()
        q_err.append(s.q_rad - q)
        dq_err.append(s.dq_rad_s - dq)
    assert np.std(q_err) == pytest.approx(0.001, rel=0.15)
    assert np.std(dq_err) == pytest.approx(0.05, rel=0.15)


def test_randomised_plant_per_episode_is_reproducible_and_in_range():
    ranges = {"payload_kg": (0.0, 0.5), "payload_com_radius_m": (0.0, 0.05), "kp_scale": (0.8, 1.2),
              "command_delay_ticks": (0, 2)}
    spec = PlantSpec(randomize=Randomization(ranges, seed=11))
    a, b = MujocoBackend(plant=spec), MujocoBackend(plant=spec)
    seen = []
    for i in range(12):
        a.reset(Q0)  # advances to episode i + 1
        seen.append(a.plant)
        assert 0.0 <= a.plant.payload_kg <= 0.5 and 0.8 <= a.plant.kp_scale <= 1.2
        assert np.linalg.norm(a.plant.payload_com_m) <= 0.05 + 1e-12
        assert a.plant.command_delay_ticks in (0, 1, 2)
        assert a.plant.randomize is None
    b.seek_episode(5)
    b.reset(Q0)
    assert b.plant == seen[4] and b.episode == 5
    assert len({p.payload_kg for p in seen}) == 12 and len({p.command_delay_ticks for p in seen}) > 1
    assert _subtree_mass_kg(b, EE_BODY) == pytest.approx(_subtree_mass_kg(MujocoBackend(), EE_BODY)
                                                        + seen[4].payload_kg, rel=1e-9)


def test_nominal_plant_is_the_embedded_model():
    be = MujocoBackend(plant=PlantSpec())
    assert PlantSpec().is_nominal and not PlantSpec().changes_model
    assert be.model.nbody == MujocoBackend().model.nbody
    assert math.isclose(PlantSpec(payload_kg=0.1).payload_radius_m, 0.035)


# ------------------------------------------------------------------ g1reach sim --plant
def _low_cmd(q_rad: np.ndarray, weight: float = 1.0) -> bytes:
    from robot_link import hg_codec as hg

    cmd = hg.LowCmd()
    idx = list(hg.LEFT_ARM_MOTOR_INDICES)
    cmd.motor_mode[idx] = 1
    cmd.q_rad[idx] = q_rad
    cmd.kp_nm_per_rad[idx] = 50.0
    cmd.kd_nm_s_per_rad[idx] = 1.5
    cmd.q_rad[hg.ARM_SDK_WEIGHT_INDEX] = weight
    return hg.encode_low_cmd(cmd)


def test_emulator_plays_the_plant(tmp_path):
    import time

    from robot_link import hg_codec as hg
    from sim_backend.emulator_cli import build_parser
    from sim_backend.emulator_config import EmulatorConfig
    from sim_backend.robot_emulator import RobotEmulator

    f = tmp_path / "plant.toml"
    f.write_text("payload_kg = 0.4\ncommand_delay_ticks = 3\nkp_scale = 0.8\nq_noise_rad = 0.002\n")
    assert build_parser().parse_args(["--plant", str(f)]).plant == str(f)
    emu = RobotEmulator(EmulatorConfig(q0_rad=tuple(Q0), plant=load_plant(f)))
    assert _subtree_mass_kg(emu.sim, EE_BODY) == pytest.approx(_subtree_mass_kg(MujocoBackend(), EE_BODY) + 0.4)
    assert emu.plant.kp_scale == 0.8 and emu.sim.plant.kp_scale == 1.0  # the emulator scales the gains itself
    emu._on_command(hg.TOPIC_ARM_SDK, _low_cmd(Q0))
    emu.step()
    assert emu.stats()["applied"] == 0  # 30 ms late
    time.sleep(0.035)
    emu.step()
    assert emu.stats()["applied"] == 1
    # the published q is noisy, the physics is not
    state = hg.decode_low_state(emu.step())
    q_pub = state.q_rad[list(hg.LEFT_ARM_MOTOR_INDICES)]
    assert 0 < np.abs(q_pub - emu.sim.true_state()[0]).max() < 0.01


def test_gravity_error_regressor_is_the_plants_gravity_exactly():
    """The model's gravity plus Y(q) theta is the MuJoCo plant's static torque, for a plant whose
    links weigh 1.1 x and whose hand carries 0.3 kg off-centre (the payload is welded in the EE
    frame, theta's frame). Tolerance 1e-9 N m: ~10 N m torques from two double-precision
    recursions (~1e-15 relative each), with room for other CPUs' summation orders."""
    from arm import load_arm_model

    arm = load_arm_model()
    com_m = (0.02, -0.01, 0.03)
    plant = MujocoBackend(plant=PlantSpec(payload_kg=0.3, payload_com_m=com_m, link_mass_scale=1.1))
    theta = np.r_[0.1, 0.3, 0.3 * np.asarray(com_m)]
    rng = np.random.default_rng(11)
    for _ in range(20):
        q = rng.uniform(arm.q_min_rad, arm.q_max_rad)
        plant.reset(q)
        bias = np.zeros(plant.model.nv)
        mujoco.mj_rne(plant.model, plant.data, 0, bias)  # at rest: gravity alone (no contact, no limit force)
        tau_plant = bias[:7]
        np.testing.assert_allclose(arm.gravity_torque(q) + arm.gravity_error_regressor(q) @ theta, tau_plant,
                                   rtol=0, atol=1e-9)
        assert np.max(np.abs(tau_plant - arm.gravity_torque(q))) > 0.1  # the plant does differ


def test_an_arm_with_the_load_is_the_loaded_plants_rigid_body_dynamics():
    """ArmModel.with_load(theta) against MuJoCo's inverse dynamics of a plant with that load
    (links 1.1 x, 0.3 kg off-centre, the payload's sphere shrunk to 1 um so that a point mass
    is exact; armature, damping, friction, contacts and joint limits off: the rigid body only). Tolerance 1e-8 N m:
    test_rnea_agrees_with_mujoco_inverse's for the nominal arm, torques ~10 N m."""
    from arm import load_arm_model

    arm = load_arm_model()
    com_m = (0.02, -0.01, 0.03)
    plant = MujocoBackend(plant=PlantSpec(payload_kg=0.3, payload_com_m=com_m, payload_radius_m=1e-6,
                                          link_mass_scale=1.1))
    plant.model.dof_armature[:] = plant.model.dof_damping[:] = plant.model.dof_frictionloss[:] = 0.0
    plant.model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT) | int(mujoco.mjtDisableBit.mjDSBL_LIMIT)
    loaded = arm.with_load(np.r_[0.1, 0.3, 0.3 * np.asarray(com_m)])
    rng = np.random.default_rng(12)
    for _ in range(20):
        q = rng.uniform(arm.q_min_rad, arm.q_max_rad)
        dq, ddq = rng.normal(0, 2, 7), rng.normal(0, 20, 7)
        plant.reset(q)
        plant.data.qvel[:], plant.data.qacc[:] = dq, ddq
        mujoco.mj_inverse(plant.model, plant.data)
        np.testing.assert_allclose(loaded.rnea(q, dq, ddq), plant.data.qfrc_inverse[:7], rtol=0, atol=1e-8)
    with pytest.raises(Exception):
        arm.with_load(np.r_[-1.0, 0, 0, 0, 0])  # links of no mass
    with pytest.raises(Exception):
        arm.with_load(np.full(4, 0.1))
