#!/usr/bin/env bash
# The GPU check of --device / --dtype (scripts/gpu_check.py says what it runs and how it judges): run from the
# repository root as `bash scripts/gpu_check.sh [--device cuda:N] [--skip eval]`; ends with one PASS / FAIL line
# per check; exit 0 all passed, 1 a check failed, 2 no CUDA device (or no Python with torch).
set -uo pipefail
cd "$(dirname "$0")/.."
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}" MUJOCO_GL="${MUJOCO_GL:-egl}"

# a Python whose torch sees CUDA: $PYTHON, else the checkout's .venv or python3 whose torch does, else the first
# of them with any torch (which then says in one line that there is no CUDA device)
PY="" CUDA="" TORCH=""
for candidate in ${PYTHON:-.venv/bin/python python3}; do
  command -v "$candidate" >/dev/null 2>&1 || continue
  read -r cuda torch_version < <("$candidate" -c "import torch; print(int(torch.cuda.is_available()), torch.__version__)" 2>/dev/null) || continue
  if [ -z "$PY" ] || [ "$cuda" = 1 ]; then PY=$candidate CUDA=$cuda TORCH=$torch_version; fi
  [ "$cuda" = 1 ] && break
done
if [ -z "$PY" ]; then
  echo "gpu_check: no Python here can import torch (tried ${PYTHON:-.venv/bin/python, python3}); set PYTHON to one with a CUDA build of torch"
  exit 2
fi
case " $* " in *" --device cpu "*) ;; *)
  if [ "$CUDA" != 1 ]; then
    echo "gpu_check: no CUDA device is visible to torch $TORCH ($PY: torch.cuda.is_available() is False); nothing was checked"
    exit 2
  fi
esac
if ! "$PY" -c "import guidedvla.devices, probes, safetensors, metaworld" 2>/dev/null; then
  # keep this machine's torch (the pyproject pins the CPU wheel of the project's own machines): the project
  # without its dependencies, then every dependency but torch
  echo "gpu_check: installing the project for $PY (pip install -e ., keeping torch $TORCH)"
  "$PY" -m pip install -q --disable-pip-version-check --no-build-isolation --no-deps -e .
  DEPS=$("$PY" -c "import tomllib; print(' '.join(d for d in tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies'] if not d.startswith('torch')))")
  # shellcheck disable=SC2086
  "$PY" -m pip install -q --disable-pip-version-check $DEPS || echo "gpu_check: some dependencies did not install; the checks that need them will fail"
fi
exec "$PY" scripts/gpu_check.py "$@"
