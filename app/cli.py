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
SPACING_HELP = ("pixel spacing in mm of a PNG/TIFF image, or of a DICOM image / DXA scan whose "
                "file has no PixelSpacing (fits and measurements refuse such files without it)")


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


def _spacing(args: argparse.Namespace) -> tuple[float, float] | None:
    """``--spacing ROW_MM COL_MM`` as a tuple, ``None`` when not given."""
    return tuple(args.spacing) if getattr(args, "spacing", None) else None  # type: ignore[return-value]


# -- verbs --------------------------------------------------------------------------------
def cmd_gui(args: argparse.Namespace) -> int:
    from intus.app.main import run_gui, smoke_gui

    if getattr(args, "smoke_test", False):
        if not args.path:
            from intus.engine.errors import InputError

            raise InputError("--smoke-test needs a PATH to open")
        return smoke_gui(args.path)
    return run_gui(args.path)


def cmd_info(args: argparse.Namespace) -> int:
    from intus.engine.io import info

    out = info(args.path, series_uid=args.series, spacing=_spacing(args))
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
    if d.get("spacing_assumed"):
        lines.append("  spacing ASSUMED: the file has no PixelSpacing, 1 mm pixels were guessed; "
                     "give --spacing ROW_MM COL_MM to fit or measure")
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
    from intus.engine.io import open_path
    from intus.engine.io.spacing import require_stated_spacing
    from intus.engine.jobs import CancelToken, Progress

    study = open_path(args.path, spacing=_spacing(args))
    if args.kind != "mesh":
        require_stated_spacing(study, "fit the body model")
    result = fit_input(study, kind=args.kind, progress=Progress(_progress(args, "fit")), cancel=CancelToken())
    result.save(Path(args.out))
    out = {"out": str(args.out), **result.metrics, "landmarks": _write_fit_landmarks(result, Path(args.out))}
    _emit(args, out, lambda d: "\n".join([f"{d['kind']} fit written to {d['out']}"]
                                         + [f"  {k}: {v}" for k, v in d.items() if k not in ("out", "kind")]))
    return 0


def _write_fit_landmarks(result: Any, folder: Path) -> list[str]:
    """The fitted body's landmark joints as ``landmarks.json`` and ``landmarks.csv`` in the fit
    folder (LPS mm; the files File > Export > landmarks writes: ``write_points`` of
    ``fit_landmarks``); none, with a note on stderr, for a fit that has no landmarks."""
    from intus.engine.errors import IntusError
    from intus.engine.fitting.base import fit_landmarks
    from intus.engine.skeleton.export import write_points

    try:
        points = fit_landmarks(result.fit)
    except IntusError as e:
        sys.stderr.write(f"intus: no landmarks file: {e}\n")
        return []
    return [str(write_points(points, folder / f"landmarks.{ext}")) for ext in ("json", "csv")]


def cmd_predict(args: argparse.Namespace) -> int:
    from intus.engine.errors import InputError
    from intus.engine.predictors import discover, input_specs, predict_to_folder

    registry = discover()
    predictor = registry.get(args.name)
    inputs: dict[str, Any] = {spec.key: args.input for spec in input_specs(predictor)}
    settings: dict[str, Any] = {}
    for item in args.setting or []:
        key, eq, value = item.partition("=")
        if not eq or not key:
            raise InputError(f"--setting takes KEY=VALUE, not {item!r}")
        settings[key.strip()] = value
    if args.skel_model is not None:  # shorthand of --setting model_file=PKL
        settings["model_file"] = str(args.skel_model)
    if args.model is not None:  # a trained model (intus train NAME): the predictor's "model" setting
        settings["model"] = str(args.model)
    if args.skeleton is not None:  # shorthand of --setting skeleton=learned|rules
        settings["skeleton"] = args.skeleton
    if args.grid is not None:  # shorthand of --setting grid=mri|mm (hit)
        settings["grid"] = args.grid.lower()
    result, written = predict_to_folder(args.name, inputs, Path(args.out), _progress(args, args.name),
                                        registry, settings)
    out = {"out": str(args.out), "predictor": args.name, "files": written,
           "metrics": result.get("metrics", {})}
    _emit(args, out, lambda d: f"{d['predictor']} prediction written to {d['out']}")
    return 0


def cmd_phantom(args: argparse.Namespace) -> int:
    from intus.engine.jobs import CancelToken, Progress
    from intus.engine.phantom.generate import generate

    studies = generate(Path(args.out), seed=args.seed, sex=args.sex, count=args.count,
                       progress=Progress(_progress(args, "phantom")), cancel=CancelToken(),
                       pose=getattr(args, "pose", None))
    result = {
        "out": str(args.out),
        "seed": args.seed,
        "studies": [{"folder": str(s.root), "name": s.name, "provenance": s.provenance} for s in studies],
    }
    _emit(args, result, lambda d: "\n".join(f"phantom written to {s['folder']}" for s in d["studies"]))
    return 0


def cmd_segment(args: argparse.Namespace) -> int:
    from intus.engine.errors import InputError
    from intus.engine.io import kind_of, open_path
    from intus.engine.io.labels import write_labels_any
    from intus.engine.io.spacing import require_stated_spacing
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
    # a DICOM-SEG references the source DICOM images: the DICOM folder / file, or a study
    # folder holding the series (e.g. a phantom's mri_dicom/, dxa_dicom/)
    source = Path(args.path) if kind_of(args.path) in ("dicom", "study") else None
    if str(args.out).lower().endswith(".dcm") and source is None:
        raise InputError("a DICOM-SEG (.dcm) references its source DICOM images, and this input is "
                         "not DICOM: write .nii.gz, .nrrd or .seg.nrrd instead", args.path)
    if args.identify and args.deidentify:
        raise InputError("--identify and --deidentify contradict each other: give one "
                         "(de-identified is the default)")
    study = open_path(args.path, spacing=_spacing(args))
    require_stated_spacing(study, "segment and measure areas and volumes")
    method = args.method or default_method(study)
    if method not in METHODS:
        raise InputError(f"unknown method {method!r} (known: {', '.join(sorted(METHODS))})")
    labels = segment(study, method, Progress(_progress(args, method)), CancelToken(), **params)
    out = write_labels_any(labels, args.out, source, deidentify=not args.identify)
    candidates = study.images + ([study.dxa.soft] if study.dxa is not None else [])
    image = next((im for im in candidates if im.shape == labels.shape), None)
    rows = to_dicts(label_stats(labels, image, total=True))
    result = {"out": str(out), "method": method, "shape": list(labels.shape),
              "labels": rows, "provenance": labels.provenance}
    _emit(args, result, _segment_text)
    return 0


def _segment_text(d: dict[str, Any]) -> str:
    lines = [f"labels written to {d['out']} ({d['method']})"]
    covers = (d.get("provenance") or {}).get("bt_covers")
    if covers:
        lines.append(f"  BT covers: {covers}")
    for r in d["labels"]:
        size = f"{r['volume_ml']:.1f} ml" if r.get("volume_ml") is not None else f"{r['area_cm2']:.1f} cm2"
        lines.append(f"  {r['name']:<10} {r['voxels']:>10} voxels  {size}")
    return "\n".join(lines)


def cmd_batch(args: argparse.Namespace) -> int:
    from intus.engine.batch import discover_subjects, parse_params, run_batch

    subjects = discover_subjects(args.inputs)
    res = run_batch(subjects, args.steps, Path(args.out), params=parse_params(args.param), workers=args.workers,
                    scheduler=args.scheduler, resume=args.resume, log_stream=None if args.quiet else sys.stderr)
    _emit(args, res.summary, lambda d: f"{d['done']} of {d['subjects']} subjects done, {d['failed']} failed; "
                                       f"results in {d['table_csv']} and {d['table_parquet']}")
    return 0 if res.failed == 0 else 1


def cmd_train(args: argparse.Namespace) -> int:
    from intus.engine.batch.run import parse_key_values
    from intus.engine.jobs import CancelToken, Progress
    from intus.engine.training import run_training

    options = parse_key_values(args.option, "--option")
    if getattr(args, "studies", None):  # positional STUDIES (e.g. intus train hit S1 S2 --out M)
        options["studies"] = [str(Path(s)) for s in args.studies]
    res = run_training(args.name, out=args.out, data=args.data, seed=args.seed, threads=args.threads,
                       progress=Progress(_progress(args, f"train {args.name}")), cancel=CancelToken(),
                       options=options, command=_train_command(args))
    out = {"name": res.name, "out": str(res.out), "card": str(res.card), "files": res.files,
           "seconds": res.seconds, "metrics": res.metrics}
    _emit(args, out, lambda d: f"{d['name']} trained into {d['out']} (model card {d['card']})")
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from intus.engine.jobs import CancelToken, Progress
    from intus.engine.report import export_report

    html = True if args.html == "" else (args.html or False)  # --html alone: beside the PDF
    written = export_report(args.study, Path(args.out), html=html,
                            identify=args.identify, predictions=args.skeleton or [],
                            progress=Progress(_progress(args, "report")), cancel=CancelToken())
    out = {"identified": bool(args.identify), **{k: str(v) for k, v in written.items()}}
    _emit(args, out, lambda d: "report written to " + " and ".join(d[k] for k in ("pdf", "html") if k in d)
          + ("" if d["identified"] else " (de-identified)"))
    return 0


def _train_command(args: argparse.Namespace) -> str:
    """The ``intus train`` command line that reproduces this training (for the model card)."""
    import shlex

    parts = ["intus", "train", args.name, *[str(s) for s in getattr(args, "studies", None) or []],
             "--seed", str(args.seed), "--threads", str(args.threads)]
    for flag, value in (("--data", args.data), ("--out", args.out)):
        if value is not None:
            parts += [flag, str(value)]
    for o in args.option or []:
        parts += ["--option", o]
    return shlex.join(parts)


# -- entry point --------------------------------------------------------------------------
def _output_args(parser: argparse.ArgumentParser, quiet: str = "no progress bar") -> None:
    """The options every command shares: ``--json`` (one JSON object on stdout) and ``-q``."""
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("-q", "--quiet", action="store_true", help=quiet)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="intus", description="Intus: the anatomy inside a body, from its outer shape.")
    p.add_argument("--version", action="version", version=f"intus {_version()}")
    p.add_argument("-v", "--verbose", action="store_true", help="log details to stderr")
    sub = p.add_subparsers(dest="verb", metavar="VERB")
    sub.required = True

    g = sub.add_parser("gui", help="open the workbench")
    g.add_argument("path", nargs="?", help="study folder, DICOM folder, NIfTI or DXA file to open")
    g.add_argument("--smoke-test", action="store_true", help="open PATH, wait until it is shown, quit "
                   "(exit 0 when it opened; checks an installed or packaged Intus)")
    g.set_defaults(func=cmd_gui)

    i = sub.add_parser("info", help="describe an image, a DICOM folder, a DXA scan or a study")
    i.add_argument("path")
    i.add_argument("--series", metavar="UID", help="series to describe in a folder with several")
    i.add_argument("--spacing", type=float, nargs=2, metavar=("ROW_MM", "COL_MM"),
                   help=SPACING_HELP)
    i.add_argument("--json", action="store_true", help="print one JSON object")
    i.set_defaults(func=cmd_info)

    d = sub.add_parser("demo", help="write the demo study")
    d.add_argument("--out", required=True, help="folder to write")
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--analytic", action="store_true",
                   help="the small analytic phantom (seconds, no body model) instead of a phantom subject")
    _output_args(d)
    d.set_defaults(func=cmd_demo)

    ft = sub.add_parser("fit", help="fit the body model to a DXA scan, an MRI volume or a surface mesh")
    ft.add_argument("path", help="study, DXA, MRI (DICOM / NIfTI) or mesh (PLY / OBJ / STL)")
    ft.add_argument("--out", required=True,
                    help="folder for the fit (parameters, mesh, metrics, landmarks.json / .csv in LPS mm)")
    ft.add_argument("--kind", choices=("dxa", "mri", "mesh"), help="which fit (default: by input)")
    ft.add_argument("--spacing", type=float, nargs=2, metavar=("ROW_MM", "COL_MM"), help=SPACING_HELP)
    _output_args(ft)
    ft.set_defaults(func=cmd_fit)

    pr = sub.add_parser("predict", help="run a predictor (skel on a fitted body, osso on a DXA scan)")
    pr.add_argument("name", help="predictor name (see the Predictors menu; e.g. skel, osso)")
    pr.add_argument("input", help="its input, e.g. a fit folder written by 'intus fit' (skel), "
                    "a DXA pair, two-frame DICOM or study folder (osso)")
    pr.add_argument("--out", required=True, help="folder for the prediction's files")
    pr.add_argument("--setting", action="append", metavar="KEY=VALUE",
                    help="a setting the predictor declares (repeatable), e.g. model_file=skel_male.pkl")
    pr.add_argument("--skel-model", metavar="PKL", help="the same as --setting model_file=PKL: for skel, run your "
                    "published SKEL model (skel_male.pkl / skel_female.pkl; needs intus[skel-published])")
    pr.add_argument("--model", metavar="PATH", help="the same as --setting model=PATH: a trained model "
                    "(e.g. written by 'intus train NAME') for a predictor that declares a 'model' setting")
    pr.add_argument("--skeleton", choices=("learned", "learned-lengths", "learned-heights", "rules"),
                    help="the same as --setting skeleton=...: for skel, the skeleton learned from ANSUR II (default: "
                    "its bone lengths and breadths, and vertical shifts within anatomical bounds; learned-lengths: "
                    "no shifts; learned-heights: unbounded shifts) or the rule-based placement")
    pr.add_argument("--grid", choices=("MRI", "mri", "mm"), help="the same as --setting grid=...: for hit, "
                    "predict on the MRI's grid (default) or on a mm grid around the body (spacing_mm, 2 mm)")
    _output_args(pr)
    pr.set_defaults(func=cmd_predict)

    ph = sub.add_parser("phantom", help="generate anatomical phantoms (body, skeleton, tissues, MRI, DXA)")
    ph.add_argument("--out", required=True, help="folder to write phantom_SEED_INDEX studies into")
    ph.add_argument("--seed", type=int, default=0)
    ph.add_argument("--sex", choices=("female", "male"), help="default: drawn 50/50")
    ph.add_argument("--count", type=int, default=1, help="number of subjects")
    ph.add_argument("--pose", choices=("random",), default=None,
                    help="pose each subject at random (arms out, legs apart, head turned); default: lying")
    _output_args(ph)
    ph.set_defaults(func=cmd_phantom)

    sg = sub.add_parser("segment", help="segment a DXA scan or an MRI volume into a label map")
    sg.add_argument("path", help="study, DICOM, NIfTI or DXA input")
    sg.add_argument("--out", required=True, help="label map to write (.nii.gz, .nrrd, .seg.nrrd, .dcm)")
    sg.add_argument("--method", help="dxa-osso, mri-classic or nnunet (default: by input kind)")
    sg.add_argument("--param", action="append", metavar="KEY=VALUE",
                    help="method parameter, e.g. --param bone_percent=18 (repeatable)")
    sg.add_argument("--spacing", type=float, nargs=2, metavar=("ROW_MM", "COL_MM"), help=SPACING_HELP)
    sg.add_argument("--identify", action="store_true",
                    help="DICOM-SEG: keep the patient name, ID, birth date and accession number of the "
                         "source, so that the SEG joins the source patient's record (default: de-identified, "
                         "pseudonyms that are the same within a run, or across runs that set "
                         "INTUS_DEIDENTIFY_SALT, and no birth date)")
    sg.add_argument("--deidentify", action="store_true", help=argparse.SUPPRESS)  # the default; kept for scripts
    _output_args(sg)
    sg.set_defaults(func=cmd_segment)

    bt = sub.add_parser("batch", help="run steps (segment, fit, predict:NAME) over a cohort on Dask")
    bt.add_argument("inputs", nargs="+", metavar="INPUTS", help="a folder of subjects (studies, DICOM folders, "
                    "DXA pairs, NIfTI, meshes), one subject, or a CSV manifest (subject, path, sex, height_m, "
                    "weight_kg)")
    bt.add_argument("--steps", required=True, help="comma-separated: segment, fit, predict:NAME (e.g. predict:skel)")
    bt.add_argument("--out", required=True, help="folder for OUT/SUBJECT/STEP/... and results.csv / .parquet")
    bt.add_argument("--scheduler", metavar="tcp://HOST:8786", help="an existing Dask cluster's scheduler "
                    "(default: a local cluster)")
    bt.add_argument("--workers", type=int, metavar="N", help="local worker processes (default: one per core; "
                    "0: run in this process, one subject after another)")
    bt.add_argument("--resume", action="store_true", help="skip the steps that are complete and valid")
    bt.add_argument("--param", action="append", metavar="STEP.KEY=VALUE",
                    help="a step's setting, e.g. fit.stage2_iterations=60 or segment.method=dxa-osso (repeatable)")
    _output_args(bt, quiet="no progress on stderr")
    bt.set_defaults(func=cmd_batch)

    tr = sub.add_parser("train", help="train a model (e.g. skeleton) and write it with its model card")
    tr.add_argument("name", help="trainer name (e.g. skeleton, hit)")
    tr.add_argument("studies", nargs="*", metavar="STUDIES", help="training studies, for trainers that take "
                    "several (hit: folders with an MRI, a tissue label map and a body fit; default: phantoms)")
    tr.add_argument("--data", metavar="PATH", help="training data (default: the trainer's own)")
    tr.add_argument("--out", metavar="DIR", help="folder for the weights and the model card "
                    "(default: the trainer's own)")
    tr.add_argument("--seed", type=int, default=0)
    tr.add_argument("--threads", type=int, default=1, help="torch threads (results are deterministic per count)")
    tr.add_argument("--option", action="append", metavar="KEY=VALUE",
                    help="a trainer option, e.g. subjects=60 (repeatable)")
    _output_args(tr)
    tr.set_defaults(func=cmd_train)

    rp = sub.add_parser("report", help="write a study's report (PDF, optionally HTML): numbers, figures, provenance")
    rp.add_argument("study", help="study folder (or any file or folder Intus opens)")
    rp.add_argument("--out", required=True, metavar="PDF", help="the PDF to write")
    rp.add_argument("--html", nargs="?", const="", default=None, metavar="HTML",
                    help="also write HTML (default: beside the PDF, .html)")
    rp.add_argument("--identify", action="store_true",
                    help="include the name, patient ID and birth date from the source DICOM (default: de-identified)")
    rp.add_argument("--skeleton", action="append", metavar="DIR",
                    help="a skeleton prediction folder (intus predict skel ... --out DIR) to report (repeatable)")
    _output_args(rp)
    rp.set_defaults(func=cmd_report)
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
    except BaseException as e:  # a Rust decoder's PanicException derives from BaseException
        if type(e).__name__ != "PanicException":
            raise  # SystemExit, GeneratorExit...
        sys.stderr.write(f"intus {args.verb}: error: a decoder failed on the input file "
                         f"(corrupt data): {str(e).splitlines()[0] if str(e) else type(e).__name__}\n")
        if args.verbose:
            traceback.print_exc()
        return EXIT_USAGE_OR_INPUT


if __name__ == "__main__":
    sys.exit(main())
