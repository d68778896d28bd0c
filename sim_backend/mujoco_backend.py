"""MuJoCo backend: the arm's rigid-body dynamics under the joint drivers' PD law.

Each control period ``dt_s`` (0.01 s) is ``n_substeps`` physics steps of the model's
timestep (0.002 s in the embedded MJCF, so 5 substeps). In every substep the driver law

    tau = kp (q_target - q) + kd (dq_cmd - dq) + tau_ff            (reference README)

is evaluated at the *current substep* state (q, dq) and clipped per joint to the actuator
limits read from the model. This mimics the real driver, which closes the PD loop faster
than the 100 Hz policy. The law runs inside MuJoCo (issue 14): the arm's actuators are
rewritten after compiling into general actuators whose fixed gain and affine bias are the
law (:meth:`MujocoBackend._configure_drivers`), so a control period is one ``ctrl``/bias
write and ``n_substeps`` bare ``mj_step`` calls; the integrator becomes Euler, which with
these actuators integrates what implicitfast integrated with the compiled motors.
``tests/mujoco_pd_reference.py`` keeps the former Python law as the tests' reference.

Passive joint properties are those of the MJCF, not set here: damping 0.05 N m s/rad,
friction loss 0.1 N m (plausible, not identified) and rotor armature 0.003609725 /
0.00425 kg m^2 (Menagerie G1); see the docstring of ``scripts/build_arm_mjcf.py``.

The plant may differ from the controller's model (``sim_backend.plant.PlantSpec``):
payload, link masses, passive joint terms and armature change the compiled model; the
realised driver gains, the torque the motor delivers, a command delay and measurement
noise act in :meth:`MujocoBackend.write_command` and the published state. With a
``[randomize]`` table every :meth:`MujocoBackend.reset` draws a new plant.

The class implements ``hw_interface.Backend`` and ``hw_interface.SimulatedPlant``
structurally. The MJCF's checks and torque limits are in :mod:`sim_backend.mujoco_model`,
the plant's compiled model in :mod:`sim_backend.mujoco_plant`, the simulated power
sensor in :mod:`sim_backend.power_sensor`. Real-time-factor measurement lives in
``benchmarks/bench_mujoco.py``.
"""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np

from arm.model import JOINT_NAMES, N_JOINTS, embedded_model_path
from hw_interface import (
    CONTROL_PERIOD_S,
    BackendClosedError,
    JointState,
    command_arrays,
    joint_array,
    within_range,
)
from sim_backend.mujoco_model import (
    MujocoModelError,
    index_or_slice,
    joint_torque_limits_nm,
    require_pd_model,
    substeps_per_period,
    torque_interval,
)
from sim_backend.mujoco_plant import ARM_CONTYPE, COLLISION_PREFIX, plant_model
from sim_backend.plant import CommandDelay, PlantNoise, PlantSpec
from sim_backend.power_sensor import SimulatedPowerSensor

#: A PD torque beyond its limit by at most this much is not counted as saturated [N m]:
#: such a clip is float rounding, e.g. of a target shaped exactly onto the limit by
#: ``safety.TorqueClamp`` (the torque is still clipped).
SATURATION_TOL_NM = 1e-9


class MujocoBackend:
    """Lock-step MuJoCo simulation of the left arm under the PD driver law.

    Args:
        model_path: MJCF file; default: the embedded ``arm/models/g1_left_arm.xml``.
        dt_s: control period [s]; default 0.01 s (paper sec:mdp). Must be an integer
            multiple of the model timestep, else :class:`ControlPeriodError`.
        q0_rad: initial configuration [rad], (7,); default: zeros.

    Attributes (after each ``write_command``):
        last_saturated: bool (7,): joint's PD torque tau_pd (before the plant's torque
            scale) was beyond [tau_min_nm, tau_max_nm] (by more than
            :data:`SATURATION_TOL_NM`) in at least one substep; computed from the law at
            each substep's state, as when the law ran in Python.
        last_saturation_fraction: fraction of the period's substeps in which any joint's
            PD torque was clipped [-].
        last_tau_applied_nm: torque applied in the last substep [N m], (7,).
        tau_min_nm, tau_max_nm: per-joint applied-torque limits read from the model as compiled [N m].

    ``read_state().tau_nm`` is the applied torque (``qfrc_actuator``) averaged over the
    substeps of the last control period; zeros after :meth:`reset`. ``power_w`` is nan.
    """

    name = "mujoco"

    def __init__(self, model_path: str | Path | None = None, dt_s: float = CONTROL_PERIOD_S,
                 q0_rad: np.ndarray | None = None, plant: PlantSpec | None = None,
                 body_collision: bool = True) -> None:
        path = Path(model_path) if model_path is not None else embedded_model_path()
        if not path.is_file():
            raise MujocoModelError(path, "model file not found")
        self.model_path = path.resolve()
        self.body_collision = bool(body_collision)
        self.plant_spec = plant if plant is not None else PlantSpec()
        self.episode = 0  # index of the realised plant's episode (randomised plants)
        self._seeked = False  # seek_episode() chose the next reset's plant
        self.plant = self.plant_spec.sample_episode(0)  # the realised plant of this episode
        self._noise_rng = self._episode_noise_rng(0)
        self._build_model(self.plant)
        self.timestep_s = float(self.model.opt.timestep)
        self.n_substeps = substeps_per_period(dt_s, self.timestep_s)
        self.dt_s = float(dt_s)
        self._closed = False
        self._steps = 0  # control periods simulated since construction [-]
        self._seq = 0
        self._sat_substeps = 0  # substeps with any clipped joint since the last reset [-]
        self._substeps = 0  # substeps since the last reset [-]
        self.power_sensor: SimulatedPowerSensor | None = None  # attach one to report a measured power
        self.reset(np.zeros(N_JOINTS) if q0_rad is None else q0_rad)

    # ------------------------------------------------------------------ set-up
    def _build_model(self, plant: PlantSpec) -> None:
        """Compile the MJCF with ``plant``'s payload, masses and passive joint terms (the
        nominal file unchanged when none differs) and map joints and actuators."""
        path = self.model_path
        try:
            if plant.changes_model or self.body_collision:
                self.model = plant_model(path, plant, self.body_collision)
            else:
                self.model = mujoco.MjModel.from_xml_path(str(path))
        except ValueError as exc:  # MuJoCo reports XML/compile errors as ValueError
            raise MujocoModelError(path, f"cannot compile: {exc}") from exc
        self.data = mujoco.MjData(self.model)
        self._map_joints_and_actuators(path)
        self._map_contacts()
        self.tau_min_nm, self.tau_max_nm, self._gear = joint_torque_limits_nm(
            self.model, self._act_ids, self._jnt_ids, path)
        # the torque interval MuJoCo itself clips to (ctrlrange only while ctrl is clamped)
        clamp_ctrl = not (self.model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CLAMPCTRL)
        self._mj_lo_nm, self._mj_hi_nm, _ = torque_interval(self.model, self._act_ids, self._jnt_ids, path,
                                                             ctrl_clamped=bool(clamp_ctrl))
        require_pd_model(self.model, self._act_ids, path)
        self._configure_drivers(plant)
        self._delay = CommandDelay(plant.command_delay_ticks)
        self._noise = PlantNoise(plant.q_noise_rad, plant.dq_noise_rad_s, self._noise_rng) \
            if (plant.q_noise_rad > 0 or plant.dq_noise_rad_s > 0) else None

    def _map_joints_and_actuators(self, path: Path) -> None:
        m = self.model
        jnt_ids = []
        for name in JOINT_NAMES:
            j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)
            if j < 0:
                raise MujocoModelError(path, f"no joint {name!r}")
            if m.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE:
                raise MujocoModelError(path, f"joint {name!r} is not a hinge")
            jnt_ids.append(j)
        act_for_joint: dict[int, int] = {}
        for a in range(m.nu):
            if m.actuator_trntype[a] != mujoco.mjtTrn.mjTRN_JOINT:
                continue
            j = int(m.actuator_trnid[a, 0])
            if j in act_for_joint:
                raise MujocoModelError(path, f"joint {j} is driven by actuators {act_for_joint[j]} and {a}")
            act_for_joint[j] = a
        missing = [JOINT_NAMES[k] for k, j in enumerate(jnt_ids) if j not in act_for_joint]
        if missing:
            raise MujocoModelError(path, f"no joint actuator for {missing}")
        self._jnt_ids = np.array(jnt_ids)
        self._act_ids = np.array([act_for_joint[j] for j in jnt_ids])
        self._qadr = m.jnt_qposadr[self._jnt_ids].copy()
        self._dofadr = m.jnt_dofadr[self._jnt_ids].copy()
        limited = m.jnt_limited[self._jnt_ids].astype(bool)
        rng = m.jnt_range[self._jnt_ids]
        self.q_min_rad = np.where(limited, rng[:, 0], -np.inf)
        self.q_max_rad = np.where(limited, rng[:, 1], np.inf)

    def _map_contacts(self) -> None:
        """Names of the collision geoms; which are the left arm's (the contact counters)."""
        m = self.model
        names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or "" for g in range(m.ngeom)]
        self._geom_names = [n[len(COLLISION_PREFIX):] if n.startswith(COLLISION_PREFIX) else n for n in names]
        self._arm_geom = np.array([n.startswith(COLLISION_PREFIX) and m.geom_contype[g] == ARM_CONTYPE
                                   for g, n in enumerate(names)], dtype=bool)

    def _configure_drivers(self, plant: PlantSpec) -> None:
        """Make the arm's actuators the joint drivers' PD law for ``plant`` (its torque
        scale; kp and kd come per command in :meth:`write_command`).

        Each actuator becomes a general actuator with a fixed gain and an affine bias:

            force = (s/g) ctrl - (s kp/g^2) length - (s kd/g^2) velocity,
            length = g q, velocity = g dq  (joint transmission, gear g)

        so with ``ctrl = kp q_target + kd dq_cmd + tau_ff`` the joint torque g force is
        s (kp (q_target - q) + kd (dq_cmd - dq) + tau_ff) = s tau_pd, evaluated by MuJoCo at
        every substep's state. The old path clipped tau_pd to [tau_min, tau_max] (= A) in
        Python, scaled it by s and let MuJoCo clip again to the interval B it applies itself
        (ctrlrange x g, forcerange x g, actuatorfrcrange); clip_B(s clip_A(x)) =
        clip_[clip_B(s lo_A), clip_B(s hi_A)](s x), so the joint's actuator torque is limited
        to that interval (``actfrclimited``/``actfrcrange``, in N m; with s <= 1 it is
        s [tau_min, tau_max]). Neither ctrl (not a torque any more) nor the actuator force
        is limited (``ctrllimited``, ``forcelimited`` off): ``actuator_force`` is then the
        unclipped law s tau_pd / g, from which :meth:`write_command` reads saturation, and
        ``qfrc_actuator`` the applied, clipped torque.

        The integrator becomes Euler (MuJoCo's Euler is implicit in joint damping only):
        implicitfast would also integrate the actuators' velocity term -kd implicitly, i.e.
        a different (damper-stabilised) driver than the one sampled per substep. With
        motor actuators, as compiled, implicitfast and Euler integrate the same terms
        implicitly (:func:`require_pd_model` checks that nothing else is velocity-dependent),
        hence ``mjDSBL_EULERDAMP`` is cleared when converting.
        """
        m, a, g = self.model, self._act_ids, self._gear
        s = float(plant.torque_scale)
        lo_nm = np.clip(s * self.tau_min_nm, self._mj_lo_nm, self._mj_hi_nm)
        hi_nm = np.clip(s * self.tau_max_nm, self._mj_lo_nm, self._mj_hi_nm)
        m.actuator_gaintype[a] = mujoco.mjtGain.mjGAIN_FIXED
        m.actuator_gainprm[a] = 0.0
        m.actuator_gainprm[a, 0] = s / g
        m.actuator_biastype[a] = mujoco.mjtBias.mjBIAS_AFFINE
        m.actuator_biasprm[a] = 0.0
        m.actuator_ctrllimited[a] = 0
        m.actuator_forcelimited[a] = 0
        m.jnt_actfrclimited[self._jnt_ids] = 1
        m.jnt_actfrcrange[self._jnt_ids] = np.stack([lo_nm, hi_nm], axis=1)
        if m.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST:
            m.opt.integrator = mujoco.mjtIntegrator.mjINT_EULER
            m.opt.disableflags &= ~int(mujoco.mjtDisableBit.mjDSBL_EULERDAMP)
        self._bias_per_gain = -s / g ** 2  # biasprm[1] = this x kp, biasprm[2] = this x kd [1/gear^2]
        self._act_sel, self._dof_sel = index_or_slice(self._act_ids), index_or_slice(self._dofadr)
        self._force_to_tau = g / s  # actuator force -> tau_pd [N m per force unit]
        self._unit_force = bool(np.all(self._force_to_tau == 1.0))
        self._sat_lo_nm = self.tau_min_nm - SATURATION_TOL_NM  # beyond these tau_pd counts as clipped [N m]
        self._sat_hi_nm = self.tau_max_nm + SATURATION_TOL_NM
        d = self.data  # views of the arrays write_command touches (fixed for this model/data)
        self._ctrl, self._biasprm = d.ctrl, m.actuator_biasprm
        self._qfrc, self._act_force = d.qfrc_actuator, d.actuator_force
        self._substep_buffers = None  # (n_substeps, nv | nu) records, allocated on the first step

    def _count_contacts(self) -> None:
        """After a substep with contacts: count the left arm's, by pair.

        Reads the contacts' geom pairs as one array (``d.contact.geom``): iterating
        ``d.contact[:ncon]`` as structs cost ~140 us per call here whatever ncon (measured,
        mujoco 4.0.1, this 2-core VM), against ~2 us for the array."""
        d, arm = self.data, self._arm_geom
        touching = False
        for g1, g2 in d.contact.geom[:d.ncon].tolist():
            if not (arm[g1] or arm[g2]):
                continue
            touching = True
            pair = (self._geom_names[g1], self._geom_names[g2]) if arm[g1] else (self._geom_names[g2], self._geom_names[g1])
            self.contact_pairs[pair] = self.contact_pairs.get(pair, 0) + 1
        self.contact_substeps += touching

    @property
    def contacts(self) -> dict:
        """Contacts of the left arm since the last :meth:`reset`: substeps with any
        contact [-] and substeps per (left-arm geom, other geom) pair [-]."""
        return {"substeps": self.contact_substeps,
                "pairs": {f"{a}|{b}": n for (a, b), n in sorted(self.contact_pairs.items())}}

    # ------------------------------------------------------------------ Protocol
    def read_state(self) -> JointState:
        """The latest sample (never blocks)."""
        self._require_open("read_state")
        return self._state

    def write_command(self, command: object) -> None:
        """Simulate one control period under ``command`` (any object with the five
        ``JointCommand`` arrays).

        The driver law runs in MuJoCo's actuators (:meth:`_configure_drivers`): per
        command, ``ctrl = kp q_target + kd dq_cmd + tau_ff`` and the bias coefficients
        -s kp / g^2, -s kd / g^2 (plant's kp, kd and torque scale s); then ``n_substeps``
        ``mj_step`` calls, one per substep, each followed only by copying two arrays
        (``qfrc_actuator``: the torque applied in that substep; ``actuator_force``: the law
        before clipping, at the substep's initial state) and counting contacts when there
        are any. The mean torque and the saturation flags come from those records after
        the loop, so every published quantity means what it meant when the law ran in
        Python (``tests/mujoco_pd_reference.py``; equal within 1e-10 rad / 1e-8 N m,
        flags and contact counts identical, ``tests/test_mujoco_backend.py``).

        Why not one ``mj_step(m, d, nstep=n_substeps)``: it leaves only the last substep's
        torque, saturation and contacts. Measured with ``benchmarks/bench_mujoco.py
        --nstep`` (2000 periods, backends interleaved call by call, this 2-core VM shared
        with other jobs, so absolute times are high): per write_command, median, slow
        tracking 590 us (Python PD) -> 331 us (this) -> 238 us (nstep); contact-rich
        saturating commands, mean 1419 -> 498 -> 375 us. The nstep call would save
        another ~25 %, but its last-substep torque differs from the period mean by up to
        0.36 N m on the tracking and 35.7 N m on the saturating commands (the README's
        energies integrate the mean), it sees saturation only in every fifth substep
        (8120 vs 8280 saturated substeps, x5 estimate) and cannot count contacts per
        substep and pair: the tables would not reproduce, so the five single calls stay.

        Raises:
            InvalidCommandError: a command array is missing, mis-shaped or non-finite
                (nothing is stepped).
            BackendClosedError: after :meth:`close`.
        """
        self._require_open("write_command")
        q_t, dq_c, kp, kd, tau_ff = self._delay.push(command_arrays(command))
        plant = self.plant
        if plant.kp_scale != 1.0 or plant.kd_scale != 1.0:
            kp, kd = kp * plant.kp_scale, kd * plant.kd_scale
        m, d, act, n = self.model, self.data, self._act_sel, self.n_substeps
        self._ctrl[act] = kp * q_t + kd * dq_c + tau_ff
        self._biasprm[act, 1] = self._bias_per_gain * kp
        self._biasprm[act, 2] = self._bias_per_gain * kd
        if self._substep_buffers is None:
            self._substep_buffers = (np.empty((n, m.nv)), np.empty((n, m.nu)))
        tau_k, force_k = self._substep_buffers
        qfrc, force = self._qfrc, self._act_force
        for k in range(n):
            mujoco.mj_step(m, d)
            if d.ncon:
                self._count_contacts()
            # both from this step's forward pass, i.e. at the substep's initial state
            tau_k[k] = qfrc
            force_k[k] = force
        tau_applied = tau_k[:, self._dof_sel]
        tau_pd = force_k[:, act]  # the law before clipping, per substep
        if not self._unit_force:
            tau_pd = tau_pd * self._force_to_tau
        clipped = (tau_pd < self._sat_lo_nm) | (tau_pd > self._sat_hi_nm)
        clipped_any = clipped.any(axis=1)
        n_sat = int(clipped_any.sum())
        self._steps += 1
        self._substeps += n
        self._sat_substeps += n_sat
        self.last_saturated = clipped.any(axis=0)
        self.last_saturation_fraction = n_sat / n
        self.last_tau_applied_nm = tau_applied[-1].copy()
        self._publish(tau_applied.sum(axis=0) / n)

    def reset(self, q_rad: np.ndarray) -> None:
        """Place the arm at rest at ``q_rad`` (within the model's joint ranges): qpos = q,
        qvel = 0, ctrl = 0, then ``mj_forward``. Saturation counters restart; the clock
        is not rewound; ``seq`` advances (the reset state is a new sample). A randomised
        plant draws its next realisation (:attr:`plant`) here; pending delayed commands
        are dropped."""
        self._require_open("reset")
        q = within_range("q_rad", joint_array("q_rad", q_rad), self.q_min_rad, self.q_max_rad)
        if self.plant_spec.randomize is not None and getattr(self, "_state", None) is not None \
                and not self._seeked:
            self.seek_episode(self.episode + 1)
        self._seeked = False
        self._delay.clear()
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[self._qadr] = q
        self.data.qvel[:] = 0.0
        self.data.ctrl[:] = 0.0
        self.model.actuator_biasprm[self._act_ids, 1:3] = 0.0  # ctrl 0 is then no torque, as with motors
        mujoco.mj_forward(self.model, self.data)
        self.last_saturated = np.zeros(N_JOINTS, dtype=bool)
        self.last_saturation_fraction = 0.0
        self.last_tau_applied_nm = np.zeros(N_JOINTS)
        self._sat_substeps = self._substeps = 0
        self.contact_substeps = 0
        self.contact_pairs: dict[tuple[str, str], int] = {}
        self._publish(np.zeros(N_JOINTS))

    def close(self) -> None:
        """Release the backend; later calls raise :class:`BackendClosedError`. Idempotent."""
        self._closed = True

    # ------------------------------------------------------------------ extras
    @property
    def saturation_fraction(self) -> float:
        """Fraction of substeps since the last reset in which any joint's PD torque was
        clipped [-] (0 before the first step)."""
        return self._sat_substeps / self._substeps if self._substeps else 0.0

    def seek_episode(self, episode: int) -> None:
        """Realise the plant of ``episode`` (randomised plants; the next :meth:`reset` then
        places the arm). Episode i's plant and noise are the same whichever process runs it."""
        if self.plant_spec.randomize is None:
            return
        previous = self.plant
        self._seeked = True
        self.episode = int(episode)
        self.plant = self.plant_spec.sample_episode(self.episode)
        self._noise_rng = self._episode_noise_rng(self.episode)
        if self.plant.changes_model or previous.changes_model:
            self._build_model(self.plant)
        else:
            self._configure_drivers(self.plant)  # the torque scale may differ
            self._delay = CommandDelay(self.plant.command_delay_ticks)
            self._noise = PlantNoise(self.plant.q_noise_rad, self.plant.dq_noise_rad_s, self._noise_rng) \
                if (self.plant.q_noise_rad > 0 or self.plant.dq_noise_rad_s > 0) else None

    def _episode_noise_rng(self, episode: int) -> np.random.Generator:
        seed = self.plant_spec.randomize.seed if self.plant_spec.randomize is not None else 0
        return np.random.default_rng([seed, int(episode), 1])

    def true_state(self) -> tuple[np.ndarray, np.ndarray]:
        """The plant's true (q [rad], dq [rad/s]), without measurement noise (copies)."""
        return self.data.qpos[self._qadr].copy(), self.data.qvel[self._dofadr].copy()

    def body_pose(self, body: str) -> tuple[np.ndarray, np.ndarray]:
        """World (pelvis) pose of a body at the current state: (p [m], R), (3,), (3, 3).

        Runs ``mj_kinematics`` first: after ``mj_step`` the stored poses belong to the
        state before the last integration.
        """
        b = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, body)
        if b < 0:
            raise MujocoModelError(self.model_path, f"no body {body!r}")
        mujoco.mj_kinematics(self.model, self.data)
        return self.data.xpos[b].copy(), self.data.xmat[b].reshape(3, 3).copy()

    # ------------------------------------------------------------------ helpers
    def _publish(self, tau_nm: np.ndarray) -> None:
        self._seq += 1
        q, dq = self.data.qpos[self._qadr].copy(), self.data.qvel[self._dofadr].copy()
        if self._noise is not None:
            q, dq = self._noise.apply(q, dq)
        power_w = float("nan")
        if self.power_sensor is not None:
            power_w = self.power_sensor.update(self._steps * self.dt_s, tau_nm, dq)
        self._state = JointState(q, dq, tau_nm, stamp_s=self._steps * self.dt_s, seq=self._seq, power_w=power_w)

    def _require_open(self, operation: str) -> None:
        if self._closed:
            raise BackendClosedError(self.name, operation)
