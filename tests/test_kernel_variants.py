"""The service gives the same answers under other CPU kernels (issue: runs on any machine).

This machine emulates other CPUs' kernels by selection: ``OPENBLAS_CORETYPE`` picks
numpy's OpenBLAS kernels (Prescott: SSE3 only, Haswell: AVX2 without AVX-512), ``MKL_CBWR``
torch's MKL code path (COMPATIBLE: the generic one, AVX). Measured on the shipped actor,
they move float32 results by up to 2.7e-6 (the old fixed 1e-6 self-check refused to start
under Prescott) and float64 ones by a few ulp. Each variant runs the self-checks and a
short service smoke (``tests/kernel_smoke.py``) in a subprocess; the answers must equal
the default kernels': every admission decision, every trial's status, outcome and tick
count, and IK solutions and energies within :data:`IK_TOL_RAD` / :data:`ENERGY_RTOL`.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
SMOKE = REPO / "tests" / "kernel_smoke.py"

VARIANTS = [
    {"OPENBLAS_CORETYPE": "Prescott"},
    {"OPENBLAS_CORETYPE": "Haswell"},
    {"MKL_CBWR": "COMPATIBLE"},
    {"MKL_CBWR": "AVX"},
]
#: IK solutions may differ by this much between kernels [rad]: the float64 solver's
#: differences measured under these variants are <= 3.1e-15 rad (a few ulp of ~1 rad); the
#: admission's decisions depend on residuals of ~1e-3 and more, so 1e-9 rad is six orders
#: below anything that could change one.
IK_TOL_RAD = 1e-9
#: Relative difference of a trial's energy between kernels [-]: measured <= 8.6e-15 (the
#: closed loop contracts, so a few ulp of difference in the actions stay a few ulp); 1e-9.
ENERGY_RTOL = 1e-9


def _run(tmp_path: Path, env_extra: dict) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_CORETYPE", "MKL_CBWR")}
    env.update(env_extra)
    env["PYTHONPATH"] = str(REPO)
    name = "_".join(f"{k}-{v}" for k, v in env_extra.items()) or "default"
    p = subprocess.run([sys.executable, str(SMOKE), str(tmp_path / name)], env=env, capture_output=True, text=True,
                       timeout=300, cwd=tmp_path)
    assert p.returncode == 0, f"{name}: the service did not start or run:\n{p.stderr[-4000:]}"
    return json.loads(p.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def baseline(tmp_path_factory):
    return _run(tmp_path_factory.mktemp("kernels"), {})


def test_the_default_kernels_admit_run_and_pass_their_checks(baseline):
    assert baseline["failure"] is None
    assert [a["admitted"] for a in baseline["admission"]] == [True] * 6 + [False, False]
    assert len(baseline["trials"]) == 3 and all(t["status"] == "succeeded" for t in baseline["trials"])


@pytest.mark.parametrize("variant", VARIANTS, ids=lambda v: ",".join(f"{k}={x}" for k, x in v.items()))
def test_another_kernel_starts_and_gives_the_same_answers(baseline, tmp_path, variant):
    got = _run(tmp_path, variant)
    assert got["failure"] is None, got["failure"]
    for c in got["checks"]:
        assert c["passed"], c
    assert [a["admitted"] for a in got["admission"]] == [a["admitted"] for a in baseline["admission"]]
    assert [a.get("error") for a in got["admission"]] == [a.get("error") for a in baseline["admission"]]
    for a, b in zip(got["admission"], baseline["admission"]):
        if b["admitted"]:
            np.testing.assert_allclose(a["ik_solution_rad"], b["ik_solution_rad"], rtol=0, atol=IK_TOL_RAD)
    assert len(got["trials"]) == len(baseline["trials"])
    for t, b in zip(got["trials"], baseline["trials"]):
        assert (t["status"], t["outcome"], t["ticks"]) == (b["status"], b["outcome"], b["ticks"])
        assert t["energy_j"] == pytest.approx(b["energy_j"], rel=ENERGY_RTOL)
