"""The arm's rigid-body inverse dynamics and end-effector pose as CasADi functions.

Built from the same Pinocchio model as :class:`arm.ArmModel` (joint placements, joint axes,
link inertias, gravity), so the solver differentiates exactly what ``ArmModel.rnea`` and
``ArmModel.fk`` compute (``tests/test_oracle.py`` compares them to 1e-10). Pinocchio's own
CasADi bindings (``pinocchio.casadi``) are not part of the ``pin`` wheel on the package
index, hence this recursion: the textbook Newton-Euler algorithm (Featherstone, *Rigid Body
Dynamics Algorithms*, 2008, sec. 5.3) for a serial chain of revolute joints about a
coordinate axis, in body coordinates.

Frames: ``R_i`` rotates body ``i`` coordinates into its parent's (Pinocchio's ``liMi``:
joint placement times the joint's rotation); the base is the pelvis frame, gravity
``model.gravity`` [m/s^2] in it (the base accelerates upwards by -g).
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from arm import ArmModel

#: Pinocchio's revolute joint types this recursion supports, with their unit axis.
_AXES = {"JointModelRX": (1.0, 0.0, 0.0), "JointModelRY": (0.0, 1.0, 0.0), "JointModelRZ": (0.0, 0.0, 1.0)}


class UnsupportedJointError(ValueError):
    """A joint of the model is not a revolute joint about a coordinate axis. Attributes:
    joint (name), kind (Pinocchio's short name)."""

    def __init__(self, joint: str, kind: str) -> None:
        self.joint, self.kind = joint, kind
        super().__init__(f"joint {joint!r} is {kind}; the symbolic dynamics support {sorted(_AXES)}")


def _rotation(axis: tuple[float, float, float], q) -> ca.SX:
    """Rotation by angle ``q`` [rad] about a coordinate axis, as a 3x3 SX."""
    c, s = ca.cos(q), ca.sin(q)
    if axis[0]:
        return ca.vertcat(ca.horzcat(1, 0, 0), ca.horzcat(0, c, -s), ca.horzcat(0, s, c))
    if axis[1]:
        return ca.vertcat(ca.horzcat(c, 0, s), ca.horzcat(0, 1, 0), ca.horzcat(-s, 0, c))
    return ca.vertcat(ca.horzcat(c, -s, 0), ca.horzcat(s, c, 0), ca.horzcat(0, 0, 1))


@dataclass(frozen=True)
class SymbolicArm:
    """CasADi functions of the arm.

    Attributes:
        rnea: (q [rad], dq [rad/s], ddq [rad/s^2]) -> tau [N m], all (n, 1): the
            rigid-body inverse dynamics with gravity (``ArmModel.rnea``).
        fk: q [rad] -> (p_pelvis_ee [m] (3, 1), R_pelvis_ee (3, 3)) (``ArmModel.fk``).
        n: number of joints.
    """

    rnea: ca.Function
    fk: ca.Function
    n: int


def symbolic_arm(arm: ArmModel) -> SymbolicArm:
    """Build :class:`SymbolicArm` from ``arm``'s Pinocchio model (a serial chain: joint i's
    parent is joint i - 1).

    Raises:
        UnsupportedJointError: a joint is not RX, RY or RZ.
        ValueError: the model is not a serial chain.
    """
    model = arm.model
    n = model.nv
    axes = []
    for i in range(1, model.njoints):
        kind = model.joints[i].shortname()
        if kind not in _AXES:
            raise UnsupportedJointError(model.names[i], kind)
        if model.parents[i] != i - 1:
            raise ValueError(f"joint {model.names[i]!r} has parent {model.parents[i]}, not {i - 1}: not a serial chain")
        axes.append(_AXES[kind])
    q, dq, ddq = ca.SX.sym("q", n), ca.SX.sym("dq", n), ca.SX.sym("ddq", n)
    g = ca.DM(np.asarray(model.gravity.linear, dtype=float))

    rot, pos, omega, f_body, n_body = [], [], [], [], []
    w, dw, a = ca.DM.zeros(3), ca.DM.zeros(3), -g  # base: at rest, accelerating by -g
    for i in range(n):
        placement = model.jointPlacements[i + 1]
        e = ca.DM(axes[i])
        R = ca.DM(np.asarray(placement.rotation)) @ _rotation(axes[i], q[i])
        p = ca.DM(np.asarray(placement.translation))
        Rt = R.T
        a = Rt @ (a + ca.cross(dw, p) + ca.cross(w, ca.cross(w, p)))  # origin of body i
        w_new = Rt @ w + e * dq[i]
        dw = Rt @ dw + e * ddq[i] + ca.cross(w_new, e * dq[i])
        w = w_new
        inertia = model.inertias[i + 1]
        c = ca.DM(np.asarray(inertia.lever))
        I_c = ca.DM(np.asarray(inertia.inertia))
        a_c = a + ca.cross(dw, c) + ca.cross(w, ca.cross(w, c))
        f = float(inertia.mass) * a_c
        rot.append(R); pos.append(p); omega.append(w)
        f_body.append(f)
        n_body.append(I_c @ dw + ca.cross(w, I_c @ w) + ca.cross(c, f))

    tau = [None] * n
    F, N = ca.DM.zeros(3), ca.DM.zeros(3)
    for i in reversed(range(n)):
        if i + 1 < n:
            RF = rot[i + 1] @ F
            F_i = f_body[i] + RF
            N_i = n_body[i] + rot[i + 1] @ N + ca.cross(pos[i + 1], RF)
        else:
            F_i, N_i = f_body[i], n_body[i]
        tau[i] = ca.dot(ca.DM(axes[i]), N_i)
        F, N = F_i, N_i
    rnea = ca.Function("rnea", [q, dq, ddq], [ca.vertcat(*tau)], ["q", "dq", "ddq"], ["tau"])

    R_o, p_o = ca.DM.eye(3), ca.DM.zeros(3)
    for i in range(n):
        p_o = p_o + R_o @ pos[i]
        R_o = R_o @ rot[i]
    ee = model.frames[arm.ee_frame_id]
    if ee.parentJoint != n:
        raise ValueError(f"end-effector frame {ee.name!r} is on joint {ee.parentJoint}, not the last joint {n}")
    p_ee = p_o + R_o @ ca.DM(np.asarray(ee.placement.translation))
    R_ee = R_o @ ca.DM(np.asarray(ee.placement.rotation))
    fk = ca.Function("fk", [q], [p_ee, R_ee], ["q"], ["p", "R"])
    return SymbolicArm(rnea, fk, n)
