#!/usr/bin/env bash
# One set-up for `make run` and `make test`: system libraries, .venv, torch, the project.
# Re-running is fast: each step checks before it acts.
set -euo pipefail
cd "$(dirname "$0")/.."

SYSTEM_PACKAGES=(xvfb xauth libegl1 libgl1 libgl1-mesa-dri libglu1-mesa libxcb-cursor0
  libxcb-icccm4 libxcb-keysyms1 libxcb-image0 libxcb-render-util0 libxcb-shape0
  libxcb-xinerama0 libxcb-randr0 libxkbcommon-x11-0 libxrender1 libxi6 libfontconfig1
  libdbus-1-3
  dicom3tools)  # dciodvfy: the tests check that every DICOM file Intus writes is valid
PYTHON=${PYTHON:-python3}
VENV=.venv
TORCH_SPEC=${INTUS_TORCH_SPEC:-torch==2.13.0}

missing=()
if command -v dpkg >/dev/null 2>&1; then
  for p in "${SYSTEM_PACKAGES[@]}"; do
    dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p")
  done
fi
if [ ${#missing[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "bootstrap: installing system libraries: ${missing[*]}"
    DEBIAN_FRONTEND=noninteractive apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
  else
    echo "bootstrap: missing system libraries; install them with:" >&2
    echo "  sudo apt-get update && sudo apt-get install -y ${missing[*]}" >&2
  fi
fi

if [ ! -x "$VENV/bin/python" ]; then
  echo "bootstrap: creating $VENV"
  "$PYTHON" -m venv "$VENV"
  "$VENV/bin/python" -m pip install -q --upgrade pip
fi
PY="$VENV/bin/python"

# Every install below runs under scripts/constraints.txt (the versions the suite was run with;
# regenerate it on purpose with scripts/lock.sh), with its torch pin replaced by the torch
# actually installed, so INTUS_TORCH_SPEC can choose another build without a conflict.
LOCK=scripts/constraints.txt
constraint="$VENV/.intus-constraints.txt"
grep -v -i -E '^torch(==|$)' "$LOCK" > "$constraint"

if ! "$PY" -c "import torch" >/dev/null 2>&1; then
  echo "bootstrap: installing $TORCH_SPEC (CPU build first, so no CUDA build is pulled)"
  "$PY" -m pip install -q -c "$constraint" "$TORCH_SPEC"
fi
torch_version=$("$PY" -c "import torch; print(torch.__version__.split('+')[0])")
echo "torch==$torch_version" >> "$constraint"

stamp="$VENV/.intus-installed"
want=$(cat pyproject.toml "$constraint" | sha256sum | cut -d' ' -f1)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  echo "bootstrap: installing intus with its dev extras (pinned by $LOCK)"
  "$PY" -m pip install -q -c "$constraint" -e ".[dev]"
  echo "$want" > "$stamp"
fi

# nnU-Net v2 for the learned-segmenter slot, without timm/torchvision (see the file's header)
nn_req=scripts/requirements-nnunet.txt
nn_stamp="$VENV/.intus-nnunet-installed"
nn_want=$(cat "$nn_req" "$constraint" | sha256sum | cut -d' ' -f1)
if [ ! -f "$nn_stamp" ] || [ "$(cat "$nn_stamp")" != "$nn_want" ]; then
  echo "bootstrap: installing nnU-Net v2 (no timm/torchvision, torch kept)"
  "$PY" -m pip install -q -c "$constraint" -r "$nn_req"
  "$PY" -m pip install -q -c "$constraint" --no-deps $(sed -n 's/^# --no-deps: //p' "$nn_req")
  echo "$nn_want" > "$nn_stamp"
fi
