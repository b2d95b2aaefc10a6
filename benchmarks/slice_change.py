"""Milliseconds per slice change with a label overlay on a 512 x 512 x 300 volume.

Run under a display (``xvfb-run -a .venv/bin/python benchmarks/slice_change.py``). Each
step moves the axial (then coronal, sagittal) slice by one, as a wheel event does, and
waits until the scrolled view has composed, uploaded and rendered the new slice. The
linked views (their crosshair moves; the 3-D view shows the slice planes) redraw lazily:
their redraws are coalesced until the changes pause for ``LAZY_RENDER_MS``, but happen at
least every ``LAZY_RENDER_MAX_MS`` during a long scroll, inside the same event loop, so
their cost is part of the steps during which they ran. Prints mean and p95 per orientation, the numpy compositing
alone, and the time until every view has redrawn once. Target (DESIGN.md): 16 ms or less.
``--compare`` measures each orientation first without the views' contiguous slice copies
(:mod:`app.model.render.slice_cache`, the former behaviour), then with them, back to back.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def make_study(nz: int = 300, ny: int = 512, nx: int = 512):
    from intus.engine.geometry import Geometry
    from intus.engine.image import Image
    from intus.engine.labels import LabelMap, LabelTable
    from intus.engine.study import Study

    g = Geometry(origin=(-200.0, -200.0, 0.0), spacing=(0.8, 0.8, 2.0))
    z = np.linspace(-1, 1, nz, dtype=np.float32)[:, None, None]
    y = np.linspace(-1, 1, ny, dtype=np.float32)[None, :, None]
    x = np.linspace(-1, 1, nx, dtype=np.float32)[None, None, :]
    r2 = (x / 0.8) ** 2 + (y / 0.6) ** 2 + (z / 0.95) ** 2
    rng = np.random.default_rng(0)
    vol = np.where(r2 < 1.0, 400.0 + 300.0 * x, 0.0).astype(np.int16)
    vol += rng.integers(0, 40, size=(1, ny, nx), dtype=np.int16)
    labels = np.zeros((nz, ny, nx), dtype=np.uint8)
    labels[r2 < 1.0] = 3
    labels[r2 < 0.8] = 2
    labels[(r2 < 0.3) & (x > 0)] = 1
    st = Study(name="bench")
    st.images.append(Image(vol, g, name="volume", modality="MR"))
    st.labels.append(LabelMap(labels, g, LabelTable.named("tissues"), name="tissues"))
    return st


def _gl_renderer(view) -> str:
    caps = view._RenderWindow.ReportCapabilities()
    line = next((l for l in caps.splitlines() if "OpenGL renderer string" in l), "")
    return line.split(":", 1)[-1].strip() or "unknown"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--size", type=int, nargs=3, default=(300, 512, 512), metavar=("NZ", "NY", "NX"))
    ap.add_argument("--compare", action="store_true",
                    help="run every orientation twice in the same process: first without the "
                         "contiguous slice copies (app.model.render.slice_cache; the baseline), then with them")
    ap.add_argument("--repeat", type=int, default=1, help="measure each orientation (pair) this many times")
    args = ap.parse_args()
    from intus.app.main import NO_DISPLAY_MESSAGE, create_application, has_display

    if not has_display():
        sys.stderr.write(NO_DISPLAY_MESSAGE.replace("make run", "python benchmarks/slice_change.py"))
        return 2
    from PySide6.QtCore import QSettings

    from intus.app.main_window import MainWindow
    from intus.engine.predictors import Registry

    app = create_application()
    t = time.perf_counter()
    st = make_study(*args.size)
    t_make = time.perf_counter() - t
    win = MainWindow(registry=Registry(), settings=QSettings(QSettings.IniFormat, QSettings.UserScope, "intus-bench"))
    win.resize(1400, 1000)
    win.show()
    for _ in range(10):
        app.processEvents()
    t = time.perf_counter()
    win.set_study(st)
    for _ in range(5):
        app.processEvents()
    t_open = time.perf_counter() - t
    views = win.slice_views + [win.view3d]

    def settle() -> float:
        t0 = time.perf_counter()
        while any(v.render_pending for v in views):
            app.processEvents()
        return (time.perf_counter() - t0) * 1e3

    from intus.app.views.base import LAZY_RENDER_3D_MAX_MS, LAZY_RENDER_3D_MS, LAZY_RENDER_MAX_MS, LAZY_RENDER_MS

    print(f"volume {args.size[2]}x{args.size[1]}x{args.size[0]} int16 + label overlay (opacity 0.5)")
    print(f"  (made in {t_make:.1f} s, shown in {t_open:.2f} s; window {win.width()}x{win.height()}, "
          f"views {win.axial.width()}x{win.axial.height()}; linked views redraw {LAZY_RENDER_MS} ms after "
          f"the changes pause, at least every {LAZY_RENDER_MAX_MS} ms; the 3-D view after "
          f"{LAZY_RENDER_3D_MS} ms, at least every {LAZY_RENDER_3D_MAX_MS} ms)")
    print(f"  OpenGL: {_gl_renderer(win.axial)}; load average {os.getloadavg()[0]:.2f} on "
          f"{os.cpu_count()} CPUs")
    worst: dict[bool, float] = {}
    rows: list[dict] = []

    def measure(view, tag: str) -> float:
        settle()
        direction = 1
        times, comp, full = [], [], []
        for n in range(args.steps):
            if not 0 <= view.index + direction < view.n_slices:
                direction = -direction
            t0 = time.perf_counter()
            view.step(direction)
            while view._render_pending:
                app.processEvents()
            times.append((time.perf_counter() - t0) * 1e3)
        settle()
        for n in range(20):  # one step, then every view redrawn
            t0 = time.perf_counter()
            view.step(-direction if n % 2 else direction)
            for v in views:
                v.render_now() if v.render_pending else None
            full.append((time.perf_counter() - t0) * 1e3)
        sc, mid = win.doc.volume, view.n_slices // 2
        upload = []
        for n in range(args.steps):  # compositing alone, on slices through the middle
            sc.cursor[view.axis] = mid + (n % 40) - 20  # (set directly: no event, no render)
            t0 = time.perf_counter()
            view._recompose()
            comp.append((time.perf_counter() - t0) * 1e3)
            t0 = time.perf_counter()
            view.render_now()  # texture upload + render of this view alone
            upload.append((time.perf_counter() - t0) * 1e3)
        settle()
        a, c, f, u = np.array(times[5:]), np.array(comp), np.array(full), np.array(upload)
        w, h = view.plane.size
        print(f"  {view.orientation:9s} ({w}x{h} px, {tag}): slice change mean {a.mean():6.2f} ms  p95 "
              f"{np.percentile(a, 95):6.2f} ms | compose {c.mean():5.2f} ms + upload/render "
              f"{u.mean():5.2f} ms | all 4 views redrawn {f.mean():6.2f} ms")
        rows.append({"view": view.orientation, "mode": tag, "pixels": [w, h], "mean_ms": float(a.mean()),
                     "p95_ms": float(np.percentile(a, 95)), "compose_ms": float(c.mean()),
                     "upload_render_ms": float(u.mean()), "all_views_redrawn_ms": float(f.mean())})
        return float(np.percentile(a, 95))

    def use_cache(on: bool) -> str:
        for v in win.slice_views:
            v.slice_cache.max_bytes = sc_mod.MAX_BYTES if on else 0
            v.slice_cache.drop()
            v._recompose()  # starts the copies where they apply
            v.request_render()
        settle()
        for v in win.slice_views:
            v.slice_cache.wait()
        return "slice copies" if on else "no slice copies"

    import intus.app.model.render.slice_cache as sc_mod

    modes = [False, True] if args.compare else [True]
    for _ in range(args.repeat):
        for view in win.slice_views:
            for mode in modes:
                tag = use_cache(mode)
                worst[mode] = max(worst.get(mode, 0.0), measure(view, tag))
    for mode in modes:
        w = worst[mode]
        label = (" with slice copies" if mode else " without slice copies") if args.compare else ""
        print(f"target 16 ms{label}: {'met' if w <= 16.0 else 'NOT met'} (worst p95 {w:.1f} ms)")
    print(f"  load average afterwards {os.getloadavg()[0]:.2f}")
    from _results import write_result

    write_result("slice_change", {"volume_kji": list(args.size), "opengl": _gl_renderer(win.axial),
                                  "steps": rows, "target_ms": 16,
                                  "worst_p95_ms": {("slice copies" if m else "no slice copies"): worst[m] for m in modes},
                                  "load_average_after": round(os.getloadavg()[0], 2)},
                 settings=vars(args))
    win.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
