"""Seconds from process launch to the main window shown, and whether torch was imported.

Run under a display: ``xvfb-run -a .venv/bin/python benchmarks/startup.py [PATH]``. The
parent starts a fresh Python that builds the window as ``intus gui`` does
(:func:`app.main.create_main_window`), waits until it is exposed and its views have
rendered, and reports back. Target (DESIGN.md): 3 s or less, torch not imported.
"""
from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def child(t0: float, path: str | None) -> int:
    sys.path.insert(0, str(ROOT))
    from intus.app.main import NO_DISPLAY_MESSAGE, create_application, create_main_window, has_display

    if not has_display():
        sys.stderr.write(NO_DISPLAY_MESSAGE)
        return 2
    app = create_application()
    win = create_main_window(None)
    while win.windowHandle() is None or not win.windowHandle().isExposed():
        app.processEvents()
    for _ in range(3):
        app.processEvents()
    shown = time.time() - t0
    out = {"shown_s": shown, "torch_imported": "torch" in sys.modules,
           "heavy_modules": sorted(m for m in ("torch", "anny", "skimage", "scipy.ndimage", "trimesh")
                                   if m in sys.modules)}
    if path:  # opening runs as a job: report how long until the study is on screen
        handle = win.open_path(path)
        while not handle.done:
            app.processEvents()
            time.sleep(0.005)
        out["opened_s"] = time.time() - t0
        out["open_state"] = handle.state
    print("RESULT " + json.dumps(out), flush=True)
    win.close()
    return 0


def main() -> int:
    if len(sys.argv) >= 3 and sys.argv[1] == "--child":
        return child(float(sys.argv[2]), sys.argv[3] if len(sys.argv) > 3 else None)
    path = sys.argv[1] if len(sys.argv) > 1 else None
    runs = []
    for _ in range(3):
        t0 = time.time()
        cmd = [sys.executable, __file__, "--child", repr(t0)] + ([path] if path else [])
        p = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=300)
        line = next((l for l in p.stdout.splitlines() if l.startswith("RESULT ")), None)
        if p.returncode != 0 or line is None:
            sys.stderr.write(p.stderr)
            return p.returncode or 1
        runs.append(json.loads(line[7:]))
    best = min(r["shown_s"] for r in runs)
    times = ", ".join(f"{r['shown_s']:.2f}" for r in runs)
    print(f"window shown after {times} s (best {best:.2f} s; "
          f"target 3 s: {'met' if best <= 3.0 else 'NOT met'})")
    print(f"torch imported at that point: {any(r['torch_imported'] for r in runs)}; "
          f"heavy modules loaded: {runs[0]['heavy_modules'] or 'none'}")
    if path:
        print(f"study {path} on screen after {runs[-1]['opened_s']:.2f} s ({runs[-1]['open_state']})")
    from _results import write_result

    write_result("startup", {"shown_s": [r["shown_s"] for r in runs], "best_shown_s": best, "target_s": 3,
                             "torch_imported": any(r["torch_imported"] for r in runs),
                             "heavy_modules": runs[0]["heavy_modules"],
                             **({"opened_s": runs[-1]["opened_s"], "open_state": runs[-1]["open_state"]} if path else {})},
                 settings={"path": path})
    assert not any(r["torch_imported"] for r in runs), "torch must not be imported on the start-up path"
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
