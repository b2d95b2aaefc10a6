"""The ``intus`` command line: ``intus VERB ... [--json]``.

``--json`` prints one JSON object on stdout; progress goes to stderr; errors go to stderr
with exit code 2 (an unexpected internal error exits 3). Nothing heavy (Qt, torch) is
imported before a verb needs it.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
import traceback
from pathlib import Path
from typing import Any, Callable, Sequence

EXIT_USAGE_OR_INPUT = 2
EXIT_INTERNAL = 3


def _emit(args: argparse.Namespace, obj: dict[str, Any], text: Callable[[dict[str, Any]], str]) -> None:
    if getattr(args, "json", False):
        sys.stdout.write(json.dumps(obj, default=_json_default) + "\n")
    else:
        sys.stdout.write(text(obj) + "\n")
    sys.stdout.flush()


def _json_default(o: Any) -> Any:
    from intus.engine.study import json_default as study_default

    return study_default(o)


def _progress(args: argparse.Namespace, title: str):
    from intus.engine.jobs import TextProgressBar

    return None if getattr(args, "quiet", False) else TextProgressBar(title)


# -- verbs --------------------------------------------------------------------------------
def cmd_gui(args: argparse.Namespace) -> int:
    from intus.app.main import run_gui

    return run_gui(args.path)


def cmd_info(args: argparse.Namespace) -> int:
    from intus.engine.io import info

    spacing = tuple(args.spacing) if args.spacing else None
    out = info(args.path, series_uid=args.series, spacing=spacing)
    _emit(args, out, _info_text)
    return 0


def _info_text(d: dict[str, Any]) -> str:
    lines = [f"{d['path']}: {d['kind']}"]
    for key in ("modality", "shape", "spacing", "origin", "value_range", "sex", "height_m", "weight_kg",
                "vertices", "faces"):
        if d.get(key) not in (None, "", []):
            lines.append(f"  {key}: {d[key]}")
    if "direction" in d:
        lines.append(f"  direction: {d['direction']}")
    for s in d.get("series", []):
        lines.append(f"  series {s.get('number')}: {s.get('description') or '(no description)'} "
                     f"[{s.get('modality')}] {s.get('files')} files  uid={s.get('uid')}")
    for w in d.get("warnings", []):
        lines.append(f"  warning: {w}")
    return "\n".join(lines)


def cmd_demo(args: argparse.Namespace) -> int:
    from intus.engine.jobs import CancelToken, Progress

    out = Path(args.out)
    progress, cancel = Progress(_progress(args, "demo")), CancelToken()
    if args.analytic:
        from intus.engine.demo import make_demo_study

        study = make_demo_study(out, seed=args.seed, progress=progress, cancel=cancel)
    else:
        from intus.engine.phantom.generate import make_phantom_study

        study = make_phantom_study(out, seed=args.seed, progress=progress, cancel=cancel)
    result = {
        "out": str(out),
        "seed": args.seed,
        "kind": "analytic" if args.analytic else "phantom",
        "images": [i.name for i in study.images],
        "labels": [l.name for l in study.labels],
        "meshes": [m.name for m in study.meshes],
        "dxa": study.dxa is not None,
        "files": study.files,
    }
    _emit(args, result, lambda d: f"demo study written to {d['out']}")
    return 0


def cmd_fit(args: argparse.Namespace) -> int:
    from intus.engine.fitting.run import fit_input
    from intus.engine.jobs import CancelToken, Progress

    result = fit_input(args.path, kind=args.kind, progress=Progress(_progress(args, "fit")), cancel=CancelToken())
    result.save(Path(args.out))
    out = {"out": str(args.out), **result.metrics}
    _emit(args, out, lambda d: "\n".join([f"{d['kind']} fit written to {d['out']}"]
                                         + [f"  {k}: {v}" for k, v in d.items() if k not in ("out", "kind")]))
    return 0


def cmd_predict(args: argparse.Namespace) -> int:
    from intus.engine.errors import InputError
    from intus.engine.predictors import discover, export_prediction

    registry = discover()
    predictor = registry.get(args.name)
    inputs: dict[str, Any] = {kind: args.input for kind in predictor.inputs}
    if args.skel_model is not None:
        if args.name != "skel":
            raise InputError(f"--skel-model is an option of the skel predictor, not of {args.name!r}")
        inputs["skel_model"] = str(args.skel_model)
    job = registry.job(args.name, inputs)
    result = job.run(_progress(args, args.name))
    written = export_prediction(predictor, result, Path(args.out))
    out = {"out": str(args.out), "predictor": args.name, "files": written,
           "metrics": result.get("metrics", {})}
    _emit(args, out, lambda d: f"{d['predictor']} prediction written to {d['out']}")
    return 0


def cmd_phantom(args: argparse.Namespace) -> int:
    from intus.engine.jobs import CancelToken, Progress
    from intus.engine.phantom.generate import generate

    studies = generate(Path(args.out), seed=args.seed, sex=args.sex, count=args.count,
                       progress=Progress(_progress(args, "phantom")), cancel=CancelToken())
    result = {
        "out": str(args.out),
        "seed": args.seed,
        "studies": [{"folder": str(s.root), "name": s.name, "provenance": s.provenance} for s in studies],
    }
    _emit(args, result, lambda d: "\n".join(f"phantom written to {s['folder']}" for s in d["studies"]))
    return 0


def cmd_segment(args: argparse.Namespace) -> int:
    from intus.engine.errors import InputError
    from intus.engine.io import open_path
    from intus.engine.io.labels import write_labels_any
    from intus.engine.jobs import CancelToken, Progress
    from intus.engine.segmentation import METHODS, default_method, segment
    from intus.engine.stats import label_stats, to_dicts

    params: dict[str, Any] = {}
    for item in args.param or []:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise InputError(f"--param takes KEY=VALUE, got {item!r}")
        try:
            params[key] = json.loads(value)
        except ValueError:
            params[key] = value
    study = open_path(args.path)
    method = args.method or default_method(study)
    if method not in METHODS:
        raise InputError(f"unknown method {method!r} (known: {', '.join(sorted(METHODS))})")
    labels = segment(study, method, Progress(_progress(args, method)), CancelToken(), **params)
    out = write_labels_any(labels, args.out)
    candidates = study.images + ([study.dxa.soft] if study.dxa is not None else [])
    image = next((im for im in candidates if im.shape == labels.shape), None)
    rows = to_dicts(label_stats(labels, image, total=True))
    result = {"out": str(out), "method": method, "shape": list(labels.shape),
              "labels": rows, "provenance": labels.provenance}
    _emit(args, result, _segment_text)
    return 0


def _segment_text(d: dict[str, Any]) -> str:
    lines = [f"labels written to {d['out']} ({d['method']})"]
    for r in d["labels"]:
        size = f"{r['volume_ml']:.1f} ml" if r.get("volume_ml") is not None else f"{r['area_cm2']:.1f} cm2"
        lines.append(f"  {r['name']:<10} {r['voxels']:>10} voxels  {size}")
    return "\n".join(lines)


# -- entry point --------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="intus", description="Intus: the anatomy inside a body, from its outer shape.")
    p.add_argument("--version", action="version", version=f"intus {_version()}")
    p.add_argument("-v", "--verbose", action="store_true", help="log details to stderr")
    sub = p.add_subparsers(dest="verb", metavar="VERB")
    sub.required = True

    g = sub.add_parser("gui", help="open the workbench")
    g.add_argument("path", nargs="?", help="study folder, DICOM folder, NIfTI or DXA file to open")
    g.set_defaults(func=cmd_gui)

    i = sub.add_parser("info", help="describe an image, a DICOM folder, a DXA scan or a study")
    i.add_argument("path")
    i.add_argument("--series", metavar="UID", help="series to describe in a folder with several")
    i.add_argument("--spacing", type=float, nargs=2, metavar=("ROW_MM", "COL_MM"),
                   help="pixel spacing of a PNG/TIFF image")
    i.add_argument("--json", action="store_true", help="print one JSON object")
    i.set_defaults(func=cmd_info)

    d = sub.add_parser("demo", help="write the demo study")
    d.add_argument("--out", required=True, help="folder to write")
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--analytic", action="store_true",
                   help="the small analytic phantom (seconds, no body model) instead of a phantom subject")
    d.add_argument("--json", action="store_true")
    d.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    d.set_defaults(func=cmd_demo)

    ft = sub.add_parser("fit", help="fit the body model to a DXA scan, an MRI volume or a surface mesh")
    ft.add_argument("path", help="study, DXA, MRI (DICOM / NIfTI) or mesh (PLY / OBJ / STL)")
    ft.add_argument("--out", required=True, help="folder for the fit (parameters, mesh, metrics)")
    ft.add_argument("--kind", choices=("dxa", "mri", "mesh"), help="which fit (default: by input)")
    ft.add_argument("--json", action="store_true")
    ft.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    ft.set_defaults(func=cmd_fit)

    pr = sub.add_parser("predict", help="run a predictor (e.g. skel) on a fitted body")
    pr.add_argument("name", help="predictor name (see the Predictors menu; e.g. skel)")
    pr.add_argument("input", help="its input, e.g. a fit folder written by 'intus fit'")
    pr.add_argument("--out", required=True, help="folder for the prediction's files")
    pr.add_argument("--skel-model", metavar="PKL", help="skel: run your published SKEL model "
                    "(skel_male.pkl / skel_female.pkl; needs intus[skel-published]) instead of Intus's skeleton")
    pr.add_argument("--json", action="store_true")
    pr.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    pr.set_defaults(func=cmd_predict)

    ph = sub.add_parser("phantom", help="generate anatomical phantoms (body, skeleton, tissues, MRI, DXA)")
    ph.add_argument("--out", required=True, help="folder to write phantom_SEED_INDEX studies into")
    ph.add_argument("--seed", type=int, default=0)
    ph.add_argument("--sex", choices=("female", "male"), help="default: drawn 50/50")
    ph.add_argument("--count", type=int, default=1, help="number of subjects")
    ph.add_argument("--json", action="store_true")
    ph.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    ph.set_defaults(func=cmd_phantom)

    sg = sub.add_parser("segment", help="segment a DXA scan or an MRI volume into a label map")
    sg.add_argument("path", help="study, DICOM, NIfTI or DXA input")
    sg.add_argument("--out", required=True, help="label map to write (.nii.gz, .nrrd, .seg.nrrd, .dcm)")
    sg.add_argument("--method", help="dxa-osso, mri-classic or nnunet (default: by input kind)")
    sg.add_argument("--param", action="append", metavar="KEY=VALUE",
                    help="method parameter, e.g. --param bone_percent=18 (repeatable)")
    sg.add_argument("--json", action="store_true")
    sg.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    sg.set_defaults(func=cmd_segment)
    return p


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("intus")
    except Exception:
        return "unknown"


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    from intus.engine.errors import IntusError

    try:
        return int(args.func(args) or 0)
    except IntusError as e:
        sys.stderr.write(f"intus {args.verb}: error: {e}\n")
        return EXIT_USAGE_OR_INPUT
    except KeyboardInterrupt:
        sys.stderr.write(f"intus {args.verb}: interrupted\n")
        return 130
    except Exception as e:  # never a bare traceback without a message
        sys.stderr.write(f"intus {args.verb}: internal error: {type(e).__name__}: {e}\n")
        if args.verbose:
            traceback.print_exc()
        return EXIT_INTERNAL


if __name__ == "__main__":
    sys.exit(main())
