#!/usr/bin/env bash
# Smoke test of a built application: write the analytic demo study with it, start its GUI
# under a virtual X server, open the study, exit 0 once it is shown (intus gui --smoke-test).
# Usage: packaging/smoke.sh [PATH/TO/intus]   (default: dist/intus/intus)
set -euo pipefail
cd "$(dirname "$0")/.."
exe=${1:-dist/intus/intus}
[ -x "$exe" ] || { echo "smoke.sh: no application at $exe (run packaging/build.sh)" >&2; exit 2; }
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
export INTUS_CACHE_DIR="$work/cache"
export INTUS_ANNY_CACHE_DIR="${INTUS_ANNY_CACHE_DIR:-$HOME/.cache/intus/anny}"
"$exe" --version
"$exe" demo --analytic --out "$work/demo" -q
"$exe" info "$work/demo/dxa" >/dev/null
export QT_QPA_PLATFORM=xcb
if timeout 300 xvfb-run -a "$exe" gui "$work/demo" --smoke-test >"$work/gui.log" 2>&1; then
  echo "smoke.sh: $exe opened the demo study and exited 0"
else
  rc=$?
  tail -20 "$work/gui.log" >&2
  echo "smoke.sh: FAILED (exit $rc)" >&2
  exit 1
fi
