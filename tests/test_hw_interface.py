"""The declared interfaces (hw_interface): every backend is a Backend, and has exactly the
capabilities the protocols' table says (what the service and the eval ask with isinstance)."""

import dataclasses

import numpy as np

from hw_interface import (
    Backend,
    BatteryBackend,
    BlendBackend,
    JointState,
    LinkStatsBackend,
    SimulatedPlant,
    StreamingBackend,
)
from robot_link.robot_backend import ZenohRobotBackend
from sim_backend.kinematic import KinematicBackend
from sim_backend.mujoco_backend import MujocoBackend

CAPABILITIES = (StreamingBackend, BlendBackend, BatteryBackend, LinkStatsBackend, SimulatedPlant)


def _members(proto) -> set[str]:
    return {n for n in [*vars(proto), *getattr(proto, "__annotations__", {})] if not n.startswith("_")}


def test_the_simulators_declare_what_they_have():
    kin, mj = KinematicBackend(), MujocoBackend()
    try:
        assert isinstance(kin, Backend) and isinstance(mj, Backend)
        assert [p.__name__ for p in CAPABILITIES if isinstance(kin, p)] == []
        assert [p.__name__ for p in CAPABILITIES if isinstance(mj, p)] == ["SimulatedPlant"]
    finally:
        kin.close()
        mj.close()


def test_the_robot_link_has_the_robot_capabilities():
    # without a session: the class carries every member of the four robot protocols
    missing = {p.__name__: sorted(m for m in _members(p) if not hasattr(ZenohRobotBackend, m))
               for p in (StreamingBackend, BlendBackend, BatteryBackend, LinkStatsBackend)}
    assert missing == {p: [] for p in missing}
    assert [m for m in sorted(_members(SimulatedPlant)) if hasattr(ZenohRobotBackend, m)] == []
    assert all(hasattr(ZenohRobotBackend, m) for m in ("read_state", "write_command", "reset", "close", "name"))


def test_every_backend_reads_the_one_joint_state():
    s = KinematicBackend().read_state()
    assert type(s) is JointState and np.isnan(s.received_s) and s.health is None
    assert {f.name for f in dataclasses.fields(JointState)} == {
        "q_rad", "dq_rad_s", "tau_nm", "stamp_s", "seq", "power_w", "received_s", "health"}
