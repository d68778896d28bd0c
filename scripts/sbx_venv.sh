#!/usr/bin/env bash
# The training venv for learner = "sbx" (issue 29): .venv-sbx layered on .venv (it sees .venv's
# packages through a .pth; `make install` first) plus the [train] extra's SBX/JAX pins. Kept
# apart from .venv because SBX's dependency tree brings uvloop, which uvicorn would then pick
# for the service and its tests.
#   scripts/sbx_venv.sh      then: .venv-sbx/bin/python -m cli.main train --learner sbx ...
set -euo pipefail
cd "$(dirname "$0")/.."
[[ -x .venv/bin/python ]] || { echo "no .venv: run make install first" >&2; exit 1; }
base=$(.venv/bin/python -c 'import site; print(site.getsitepackages()[0])')
"$(.venv/bin/python -c 'import sys; print(sys._base_executable)')" -m venv .venv-sbx
own=$(.venv-sbx/bin/python -c 'import site; print(site.getsitepackages()[0])')
echo "import site; site.addsitedir('$base')" >"$own/main_venv.pth"
pins=$(.venv/bin/python - <<'PY'
import tomllib
train = tomllib.load(open("pyproject.toml", "rb"))["project"]["optional-dependencies"]["train"]
print(" ".join(d for d in train if d.split("==")[0] in ("sbx-rl", "jax", "jaxlib", "flax", "optax")))
PY
)
# shellcheck disable=SC2086
.venv-sbx/bin/pip install -q $pins
.venv-sbx/bin/python -c 'import sbx, jax, training.learners; print("sbx", sbx.__version__, "jax", jax.__version__, jax.devices())'
