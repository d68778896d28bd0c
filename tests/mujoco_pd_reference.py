"""The MuJoCo backend's former driver path, kept only as the reference of the tests and
of ``benchmarks/bench_mujoco.py``: the PD law evaluated in Python around every
``mj_step``, on the model as compiled (motor actuators, the MJCF's implicitfast
integrator), and the former contact count. ``sim_backend.mujoco_backend.MujocoBackend`` runs the same law inside
MuJoCo's actuators; ``tests/test_mujoco_backend.py`` checks that both agree.
"""

from __future__ import annotations

import mujoco
import numpy as np

from arm.model import N_JOINTS
from sim_backend.mujoco_backend import SATURATION_TOL_NM, MujocoBackend
from sim_backend.plant import PlantSpec
from hw_interface import command_arrays


class PythonPDBackend(MujocoBackend):
    """:class:`MujocoBackend` with the driver law in Python (the code before issue 14's
    move into MuJoCo's actuators, unchanged): per substep tau_pd = kp (q_t - q) +
    kd (dq_c - dq) + tau_ff at the substep's state, clipped to [tau_min, tau_max],
    ctrl = torque_scale clip(tau_pd) / gear, one ``mj_step``."""

    def _configure_drivers(self, plant: PlantSpec) -> None:
        """Keep the compiled motor actuators and integrator."""

    def _count_contacts(self) -> None:
        """The former contact count (iterating the contact structs), unchanged."""
        d, arm = self.data, self._arm_geom
        touching = False
        for c in d.contact[:d.ncon]:
            g1, g2 = int(c.geom1), int(c.geom2)
            if not (arm[g1] or arm[g2]):
                continue
            touching = True
            pair = (self._geom_names[g1], self._geom_names[g2]) if arm[g1] else (self._geom_names[g2], self._geom_names[g1])
            self.contact_pairs[pair] = self.contact_pairs.get(pair, 0) + 1
        self.contact_substeps += touching

    def write_command(self, command: object) -> None:
        self._require_open("write_command")
        q_t, dq_c, kp, kd, tau_ff = self._delay.push(command_arrays(command))
        plant = self.plant
        if plant.kp_scale != 1.0 or plant.kd_scale != 1.0:
            kp, kd = kp * plant.kp_scale, kd * plant.kd_scale
        torque_scale = plant.torque_scale
        m, d = self.model, self.data
        qadr, dofadr, act = self._qadr, self._dofadr, self._act_ids
        lo, hi, gear = self.tau_min_nm, self.tau_max_nm, self._gear
        tau_sum = np.zeros(N_JOINTS)
        saturated = np.zeros(N_JOINTS, dtype=bool)
        n_sat = 0
        for _ in range(self.n_substeps):
            tau_pd = kp * (q_t - d.qpos[qadr]) + kd * (dq_c - d.qvel[dofadr]) + tau_ff
            clipped = (tau_pd < lo - SATURATION_TOL_NM) | (tau_pd > hi + SATURATION_TOL_NM)
            d.ctrl[act] = torque_scale * np.clip(tau_pd, lo, hi) / gear
            mujoco.mj_step(m, d)
            if d.ncon:
                self._count_contacts()
            # qfrc_actuator is computed in this step's forward pass from the ctrl above
            tau_applied = d.qfrc_actuator[dofadr]
            tau_sum += tau_applied
            saturated |= clipped
            n_sat += bool(clipped.any())
        self._steps += 1
        self._substeps += self.n_substeps
        self._sat_substeps += n_sat
        self.last_saturated = saturated
        self.last_saturation_fraction = n_sat / self.n_substeps
        self.last_tau_applied_nm = tau_applied.copy()
        self._publish(tau_sum / self.n_substeps)
