"""SO(3) helpers and the constellation distance of the paper (eq:constellation_points-eq:d_con).

All functions are vectorised over a leading batch axis where noted; rotations map
EE coordinates to pelvis coordinates.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

#: Number of constellation points N_c (paper sec:reward).
N_CONSTELLATION = 4
#: Constellation radius r_c [m] (paper sec:reward).
CONSTELLATION_RADIUS_M = 0.12


def log3(R: np.ndarray) -> np.ndarray:
    """Logarithm of SO(3): rotation vector (axis * angle) [rad] of R.

    Args:
        R: rotation matrices, shape (..., 3, 3).
    Returns:
        rotation vectors, shape (..., 3), angle in [0, pi].
    """
    R = np.asarray(R, dtype=float)
    tr = R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2]
    cos = np.clip((tr - 1.0) * 0.5, -1.0, 1.0)
    theta = np.arccos(cos)
    vee = np.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], axis=-1
    )
    sin = np.sin(theta)
    small = theta < 1e-6
    near_pi = theta > np.pi - 1e-3
    # regular branch: theta / (2 sin theta) * vee
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = np.where(small, 0.5 + theta**2 / 12.0, theta / (2.0 * np.where(small, 1.0, sin)))
    out = scale[..., None] * vee
    if np.any(near_pi):
        # near pi: axis from the diagonal of (R + I)/2 = a a^T (+ small antisymmetric part)
        Rp = R[near_pi]
        th = theta[near_pi]
        B = 0.5 * (Rp + np.eye(3))
        diag = np.clip(np.stack([B[:, 0, 0], B[:, 1, 1], B[:, 2, 2]], axis=-1), 0.0, None)
        k = np.argmax(diag, axis=-1)
        idx = np.arange(len(k))
        col = B[idx, :, k]  # column k of a a^T = a_k * a
        axis = col / np.sqrt(np.maximum(diag[idx, k], 1e-12))[:, None]
        # fix the sign with the antisymmetric part (sin theta * a)
        v = vee[near_pi]
        sign = np.where(np.sum(axis * v, axis=-1) < 0.0, -1.0, 1.0)
        axis = axis * sign[:, None]
        axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
        out[near_pi] = axis * th[:, None]
    return out


def exp3(w: np.ndarray) -> np.ndarray:
    """Exponential of so(3): rotation matrix of rotation vector w [rad], shape (..., 3) -> (..., 3, 3)."""
    w = np.asarray(w, dtype=float)
    theta = np.linalg.norm(w, axis=-1)
    K = np.zeros(w.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2] = -w[..., 2], w[..., 1]
    K[..., 1, 0], K[..., 1, 2] = w[..., 2], -w[..., 0]
    K[..., 2, 0], K[..., 2, 1] = -w[..., 1], w[..., 0]
    small = theta < 1e-8
    t = np.where(small, 1.0, theta)
    A = np.where(small, 1.0 - theta**2 / 6.0, np.sin(t) / t)
    B = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(t)) / t**2)
    return np.eye(3) + A[..., None, None] * K + B[..., None, None] * (K @ K)


def orientation_error(R_target: np.ndarray, R: np.ndarray) -> np.ndarray:
    """e_o = Log(R* R^T) [rad], expressed in the pelvis frame (paper eq:state).

    Shapes (..., 3, 3) -> (..., 3). One pair of (3, 3) matrices (the control loop's tick)
    goes to Pinocchio's ``log3`` (6 us against 90 us for the batched numpy form here,
    measured on this 2-core VM; equal to 1e-15 away from an angle of pi, where Pinocchio's
    is the exact one); batches use :func:`log3` (Pinocchio's has no batched form).
    """
    if np.shape(R_target) == (3, 3) and np.shape(R) == (3, 3):
        return pin.log3(np.asarray(R_target, dtype=float) @ np.asarray(R, dtype=float).T)
    return log3(R_target @ np.swapaxes(R, -1, -2))


def constellation_offsets(n_points: int = N_CONSTELLATION, radius_m: float = CONSTELLATION_RADIUS_M) -> np.ndarray:
    """c_k = r_c [cos th_k, sin th_k, 0], th_k = 2 pi k / N_c, in the EE frame [m]; shape (N_c, 3)."""
    th = 2.0 * np.pi * np.arange(n_points) / n_points
    return radius_m * np.stack([np.cos(th), np.sin(th), np.zeros_like(th)], axis=-1)


def constellation_points(p: np.ndarray, R: np.ndarray, offsets: np.ndarray | None = None) -> np.ndarray:
    """x_k = p + R c_k (eq:con_current / eq:con_target) in the pelvis frame [m].

    Shapes: p (..., 3), R (..., 3, 3) -> (..., N_c, 3).
    """
    c = constellation_offsets() if offsets is None else offsets
    return p[..., None, :] + np.einsum("...ij,kj->...ki", R, c)


def constellation_distance(
    p: np.ndarray, R: np.ndarray, p_target: np.ndarray, R_target: np.ndarray, offsets: np.ndarray | None = None
) -> np.ndarray:
    """d_con = 1/N_c sum_k ||x_k - x_k*||^2 [m^2] (eq:d_con); batched over leading axes."""
    diff = constellation_points(p, R, offsets) - constellation_points(p_target, R_target, offsets)
    return np.mean(np.sum(diff * diff, axis=-1), axis=-1)


def quat_wxyz_to_matrix(q: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) -> rotation matrix; shape (..., 4) -> (..., 3, 3)."""
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - w * z)
    R[..., 0, 2] = 2 * (x * z + w * y)
    R[..., 1, 0] = 2 * (x * y + w * z)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - w * x)
    R[..., 2, 0] = 2 * (x * z - w * y)
    R[..., 2, 1] = 2 * (y * z + w * x)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def matrix_to_quat_wxyz(R: np.ndarray) -> np.ndarray:
    """Rotation matrix -> unit quaternion (w, x, y, z) with w >= 0; shape (3, 3) -> (4,)."""
    R = np.asarray(R, dtype=float)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = np.array([0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s])
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(max(1.0 + R[i, i] - R[j, j] - R[k, k], 1e-12))
        q = np.empty(4)
        q[0] = (R[k, j] - R[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (R[j, i] + R[i, j]) / s
        q[1 + k] = (R[k, i] + R[i, k]) / s
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q
