"""Start-up self-checks of the frozen actor, with tolerances derived from the precision compared.

Two kinds of check, for two kinds of fault:

- **A wrong copy** (weights transposed, a layer missing, the ``.pt`` and ``.npz`` from two
  exports, a corrupt file) changes the actions by ~1e-2 or more. The checks that guard
  against it compare float64 with float64: the ``.npz`` function against the reference
  actions in the card (written by torch in float64 at export), and, where torch is
  installed, against the ``.pt`` evaluated by torch in float64. Their tolerance is
  ~1e-13: a wrong copy fails them by eleven orders of magnitude.
- **Kernel noise.** Two correct float32 evaluations differ by rounding, and by how much
  depends on the CPU kernel (summation order, FMA, blocking): measured on the shipped actor,
  1.8e-6 (AMD EPYC, AVX2), 9.1e-7 (this Xeon, AVX-512), 2.3e-6 with ``OPENBLAS_CORETYPE=
  Prescott``, 1.1e-6 on aarch64. A fixed 1e-6 refused the actor on every CPU but the one it
  was written on. The float32 check (torch's float32 path against the float64 function)
  has its tolerance from an error model instead.

The error model (:func:`rounding_sigma`): each dot product of fan-in n computed in a
precision of unit roundoff u carries a rounding error of standard deviation
u * sqrt(n/2) * ||w * h||_2 (sequential summation, errors independent: the worst common
order; blocked and pairwise sums are smaller); errors propagate through the next layers
as a linear map (variance through W**2), through ReLU where it is active, through tanh
times its slope 1 - a**2, plus the rounding of tanh itself (u |a|). Measured against it on
the shipped actor (64 observations x 7 actions): |torch float32 - exact| / sigma at most
0.66 (MKL), |numpy float32 - exact| / sigma at most 0.98 (OpenBLAS SkylakeX kernels),
1.06 with ``OPENBLAS_CORETYPE=Prescott``. The tolerance per element is
:data:`SIGMA_MULTIPLE` * sqrt(2) * sigma + :data:`ULP_FLOOR` * u: two independent
evaluations (sqrt 2), six standard deviations. The worst-case (Higham) bound,
gamma_n |W| |h|, is 0.08 for float32 here: true, and useless.

The service runs float64 everywhere (:class:`policy_runtime.actor.FrozenActor`), so its
decisions do not depend on these kernel differences; the float32 check only confirms that
the torch artifact and the numpy artifact are one function.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

#: Standard deviations of the rounding-error model a difference may reach [-]: measured
#: ratios are <= 1.06 (module docstring); a Gaussian exceeds 6 sigma with probability 2e-9
#: per element, i.e. never in 448 elements x the kernels in use.
SIGMA_MULTIPLE = 6.0
#: Absolute floor of a tolerance in units of the compared precision's unit roundoff [-]:
#: for an action near 0 the model's sigma vanishes, while tanh's own rounding and the
#: output's representation still carry a few ulp.
ULP_FLOOR = 8.0
#: Unit roundoff of IEEE binary32 / binary64 [-].
U_FLOAT32 = 2.0 ** -24
U_FLOAT64 = 2.0 ** -53
#: The card's key of the self-check reference (observations and float64 actions).
REFERENCE_CARD_KEY = "self_check"
#: Observations in the card's reference: normal(0, 1) rounded to float32, seed 0 [-].
REFERENCE_OBSERVATIONS = 64


@dataclass(frozen=True)
class CheckResult:
    """One self-check. Attributes: name, passed, max_abs_diff [-] (actions in [-1, 1]),
    tolerance [-] at the element with the smallest margin, margin [-] (min over elements of
    tolerance / |difference|; inf when the two are identical; < 1 fails), what (one line:
    what is compared), hint (what to do when it fails), worst (observation index, action
    index, value a, value b) at that element."""

    name: str
    passed: bool
    max_abs_diff: float
    tolerance: float
    margin: float
    what: str
    hint: str
    worst: tuple[int, int, float, float] | None = None

    def to_dict(self) -> dict:
        d = asdict(self)
        d["margin"] = None if not np.isfinite(self.margin) else self.margin
        return d

    def line(self) -> str:
        status = "ok  " if self.passed else "FAIL"
        margin = "inf" if not np.isfinite(self.margin) else f"{self.margin:.3g}"
        return f"{status} {self.name:34s} max|diff| {self.max_abs_diff:9.3g}  tolerance {self.tolerance:9.3g}  margin {margin:>7s}  ({self.what})"


class SelfCheckError(ValueError):
    """A self-check failed. Attributes: result (:class:`CheckResult`), artifact (path)."""

    def __init__(self, result: CheckResult, artifact: str) -> None:
        self.result, self.artifact = result, artifact
        w = result.worst
        where = f" at observation {w[0]}, action {w[1]}: {w[2]!r} vs {w[3]!r}" if w else ""
        super().__init__(f"actor self-check {result.name!r} failed for {artifact}: max |difference| "
                         f"{result.max_abs_diff:.3g} exceeds the tolerance {result.tolerance:.3g}{where} "
                         f"({result.what}). {result.hint}")


def importable(module: str) -> bool:
    """Whether ``module`` can be imported here (without importing it)."""
    import importlib.util

    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        return False


def rounding_sigma(layers: list[tuple[np.ndarray, np.ndarray]], obs: np.ndarray, unit_roundoff: float,
                   squash: bool = True) -> np.ndarray:
    """Standard deviation (N, act_dim) of the rounding error of the MLP's actions evaluated in
    a precision of ``unit_roundoff`` on observations ``obs`` (N, obs_dim), by the model of the
    module docstring (computed in float64); ``squash=False``: of the last layer's linear
    output, before the tanh."""
    u = float(unit_roundoff)
    h = np.asarray(obs, dtype=np.float64)
    var = np.zeros_like(h)
    for k, (W, b) in enumerate(layers):
        W64, b64 = W.astype(np.float64), b.astype(np.float64)
        n = W64.shape[1] + 1  # the bias is one more term of the sum
        z = h @ W64.T + b64
        var = var @ (W64.T ** 2) + u * u * (n / 2.0) * ((h ** 2) @ (W64.T ** 2) + b64 ** 2)
        if k < len(layers) - 1:
            active = z > 0
            var, h = np.where(active, var, 0.0), np.where(active, z, 0.0)
        elif not squash:
            h = z
        else:
            h = np.tanh(z)
            var = (1.0 - h * h) ** 2 * var + (u * h) ** 2
    return np.sqrt(var)


def compare(name: str, a: np.ndarray, b: np.ndarray, sigma: np.ndarray, unit_roundoff: float, what: str,
            hint: str) -> CheckResult:
    """Compare two evaluations elementwise with the tolerance of the module docstring."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    tol = SIGMA_MULTIPLE * np.sqrt(2.0) * sigma + ULP_FLOOR * unit_roundoff
    diff = np.abs(a - b)
    if not np.all(np.isfinite(diff)):
        bad = np.argwhere(~np.isfinite(diff))[0]
        i, j = int(bad[0]), int(bad[1])
        return CheckResult(name, False, float("inf"), float(tol[i, j]), 0.0, what, hint, (i, j, float(a[i, j]), float(b[i, j])))
    with np.errstate(divide="ignore"):
        ratio = np.where(diff > 0, tol / np.where(diff > 0, diff, 1.0), np.inf)
    i, j = (int(x) for x in np.unravel_index(np.argmin(ratio), ratio.shape))
    margin = float(ratio[i, j])
    at_max = np.unravel_index(np.argmax(diff), diff.shape)
    return CheckResult(name, bool(margin >= 1.0), float(diff[at_max]), float(tol[at_max]), margin, what, hint,
                       (i, j, float(a[i, j]), float(b[i, j])))


def reference_observations(obs_dim: int, n: int = REFERENCE_OBSERVATIONS) -> np.ndarray:
    """The export's check observations: normal(0, 1), seed 0, rounded to float32 (N, obs_dim)."""
    return np.random.default_rng(0).normal(size=(n, obs_dim)).astype(np.float32)


HINT_CARD = ("The weights file and its card disagree: the artifact is corrupt or its files come from two exports. "
             "Re-export it (python -m policy_runtime.torch_actor --write-npz NAME.pt, needs g1reach[train]) or "
             "reinstall the package.")
HINT_PT = ("The .pt and the .npz hold different weights: they come from two exports. Re-export the .npz from the "
           ".pt (python -m policy_runtime.torch_actor --write-npz NAME.pt).")
HINT_F32 = ("torch's float32 result is further from the float64 function than float32 rounding allows: torch may "
            "run reduced precision (torch.get_float32_matmul_precision() must be 'highest'; no oneDNN bf16/TF32 "
            "overrides) or the .pt is not the .npz. The service itself runs float64 and is not affected; run "
            "'g1reach check --json FILE' and report the file.")


#: Pinocchio's and MuJoCo's forward kinematics of the embedded MJCF may differ by this
#: much [m for positions, - for rotation-matrix entries]: both chain ~12 float64
#: transforms over ~0.5 m (error ~12 x 1.1e-16 x 0.5 m ~ 1e-15; measured 1.9e-15 on 64
#: random configurations); 1e-12 is a thousand times that and nine orders of magnitude
#: below a wrongly parsed joint axis or offset (>= 1e-3).
FK_AGREEMENT_TOL = 1e-12
#: Random configurations of the kinematics check (uniform within the joint limits, seed 0).
FK_CHECK_CONFIGURATIONS = 64


def arm_kinematics_check(arm=None) -> CheckResult:
    """Pinocchio's FK of the embedded arm model against MuJoCo's on the same file: the two
    libraries' builds on this machine compute one arm (end-effector position and rotation)."""
    import mujoco

    from arm import embedded_model_path, load_arm_model

    arm = arm or load_arm_model()
    model = mujoco.MjModel.from_xml_path(str(embedded_model_path()))
    data = mujoco.MjData(model)
    body = model.body(arm.ee_frame).id
    rng = np.random.default_rng(0)
    worst, worst_at = 0.0, None
    for i in range(FK_CHECK_CONFIGURATIONS):
        q = rng.uniform(arm.q_min_rad, arm.q_max_rad)
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        p, R = arm.fk(q)
        d = np.concatenate([np.abs(data.xpos[body] - p), np.abs(data.xmat[body].reshape(3, 3) - R).ravel()])
        if d.max() > worst:
            k = int(np.argmax(d))
            worst = float(d.max())
            a = np.concatenate([data.xpos[body], data.xmat[body]])
            b = np.concatenate([p, R.ravel()])
            worst_at = (i, k, float(a[k]), float(b[k]))
    margin = FK_AGREEMENT_TOL / worst if worst > 0 else float("inf")
    return CheckResult("arm_fk_pinocchio_vs_mujoco", worst <= FK_AGREEMENT_TOL, worst, FK_AGREEMENT_TOL, margin,
                       "Pinocchio's and MuJoCo's forward kinematics of the embedded arm (m, rotation entries)",
                       "The two libraries read the arm model differently on this machine: reinstall pin and mujoco "
                       "at the pinned versions (pyproject.toml) and run 'g1reach check' again.", worst_at)


def machine_facts() -> dict:
    """What decides the numerics here: CPU, architecture, Python, numpy's BLAS, torch."""
    import os
    import platform

    cpu = platform.processor() or ""
    try:
        for line in open("/proc/cpuinfo"):
            if line.lower().startswith(("model name", "cpu part", "hardware")):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    blas = {}
    try:
        cfg = np.show_config(mode="dicts")
        b = cfg.get("Build Dependencies", {}).get("blas", {})
        blas = {"name": b.get("name"), "version": b.get("version")}
    except Exception:  # numpy's config layout is informational only
        pass
    try:
        from numpy._core._multiarray_umath import __cpu_features__ as feats

        simd = [k for k in ("AVX512F", "AVX2", "FMA3", "ASIMD", "SVE") if feats.get(k)]
    except ImportError:
        simd = []
    env = {k: os.environ[k] for k in ("OPENBLAS_CORETYPE", "MKL_CBWR", "ATEN_CPU_CAPABILITY", "OMP_NUM_THREADS")
           if k in os.environ}
    torch_version = None
    if importable("torch"):
        import torch

        torch_version = torch.__version__
    return {"machine": platform.machine(), "cpu": cpu, "python": platform.python_version(),
            "numpy": np.__version__, "blas": blas, "simd": simd, "kernel_env": env, "torch": torch_version}
