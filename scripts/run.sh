#!/usr/bin/env bash
# Open the workbench on the demo study (written once into the per-user cache).
set -euo pipefail
cd "$(dirname "$0")/.."
if [ -z "${DISPLAY:-}" ] && [ -z "${WAYLAND_DISPLAY:-}" ] && [ "${QT_QPA_PLATFORM:-}" != "offscreen" ]; then
  echo "make run: no display found (DISPLAY is not set)." >&2
  echo "  On a machine without a screen run it under a virtual X server:  xvfb-run -a make run" >&2
  exit 2
fi
demo=$(.venv/bin/python -c "from intus.engine.paths import demo_dir; print(demo_dir())")
if [ ! -f "$demo/study.json" ]; then
  echo "make run: writing the demo study to $demo"
  .venv/bin/intus demo --out "$demo"
fi
exec .venv/bin/intus gui "$demo"
