"""HIT tissues on held-out phantoms: Dice per tissue and tissue-fraction error for the HIT
predictor, the same network without the shape code, chance, and the classical MRI
segmentation of the same scans; inference time and peak memory.

    .venv/bin/python benchmarks/hit_tissues.py [--seed 202] [--count 30] [--model M.npz]
        [--baseline NOSHAPE.npz] [--chance chance.npz] [--threads 1] [--mm-count 1] [--card MODEL_CARD.md]

Phantoms ``0 .. count-1`` of ``--seed`` (:func:`engine.hit.data.phantom_example`: 4 x 4 x 10 mm
MRI, cached under ``$INTUS_HIT_CACHE``; a seed the shipped model was not trained on: it used
seed 101), each with its known body as the fit. Methods, all on the MRI grid:

* ``hit``: :func:`engine.hit.infer.predict_tissues` with ``--model`` (default the shipped
  weights), coarse to fine from 8 mm, meshes included (timed, peak memory by tracemalloc);
* ``no_shape_code``: ``--baseline``, a network trained identically with ``use_shape=false``
  (HIT's published design: the point only);
* ``chance``: the arg-max of the training set's class frequencies per 20 mm cell of canonical
  space (``--chance``, written by ``intus train hit``) at each voxel within 8 mm of the body;
* ``mri_classic``: :func:`engine.segmentation.mri.segment_mri` of the phantom's MRI.

Scores against the phantom truth: Dice of BT (all truth bones, and ``BT_long_hip``: only the
truth BT of HIT's bones -- long bones and hip, :data:`engine.segmentation.mri.BT_BONES` --
with the other bones' voxels left out of the scoring), LT, SAT, IMVAT; tissue fraction of the
body (all but E) and its absolute error in percentage points. ``--mm-count`` phantoms are
also predicted on a 2 mm grid around the body (time, points evaluated). Figures:
``benchmarks/results/hit_tissues.json``, rewritten after every phantom. ``--card``: at the end,
the model card's section "Voxel scores on held-out phantoms" is (re)written from these figures
(:func:`card_section`; everything above it, the trainer's card, is kept) and the card's hash in
the ``model_card.json`` beside it is refreshed.
"""
from __future__ import annotations

import argparse
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from intus.engine.hit.data import phantom_example  # noqa: E402
from intus.engine.hit.infer import chance_labels, load_model, mm_grid, predict_tissues  # noqa: E402
from intus.engine.hit.prediction import CLASSES, volumes_and_fractions  # noqa: E402
from intus.engine.hit.train import dice, load_chance  # noqa: E402
from intus.engine.paths import resources_dir  # noqa: E402

from _results import write_result  # noqa: E402

BODY = CLASSES[1:]


def scores(pred: np.ndarray, truth: np.ndarray, long_bt: np.ndarray, voxel_mm3: float) -> dict:
    d = {name: dice(pred, truth, k) for k, name in enumerate(CLASSES) if k}
    other_bone = (truth == 1) & ~long_bt
    d["BT_long_hip"] = dice(pred, truth, 1, mask=~other_bone)
    _, fp = volumes_and_fractions(pred, voxel_mm3)
    _, ft = volumes_and_fractions(truth, voxel_mm3)
    return {"dice": d, "fraction": fp, "fraction_error_pp": {n: abs(fp[n] - ft[n]) * 100.0 for n in BODY}}


def summary(rows: list[dict], method: str) -> dict:
    out: dict = {"dice_mean": {}, "dice_sd": {}, "fraction_error_pp_mean": {}}
    keys = list(rows[0][method]["dice"]) if rows else []
    for k in keys:
        v = np.array([r[method]["dice"][k] for r in rows if r[method]["dice"][k] is not None], float)
        out["dice_mean"][k] = float(v.mean()) if len(v) else None
        out["dice_sd"][k] = float(v.std()) if len(v) else None
    for n in BODY:
        out["fraction_error_pp_mean"][n] = float(np.mean([r[method]["fraction_error_pp"][n] for r in rows]))
    out["fraction_error_pp_mean_all"] = float(np.mean(list(out["fraction_error_pp_mean"].values())))
    return out


CARD_SECTION = "## Voxel scores on held-out phantoms"
METHOD_NAMES = {"hit": "this network", "no_shape_code": "same network, no shape code (HIT's published design)",
                "chance": "chance (training occupancy, 20 mm cells)", "mri_classic": "classical MRI segmentation"}


def card_section(result: dict, training: dict | None = None) -> str:
    """The model card's benchmark section (Markdown) from a ``hit_tissues`` result
    (:func:`_results.write_result`'s dict); ``training``: the weights' ``model_card.json``
    (its command and time are quoted)."""
    num = result["numbers"]
    lines = []
    if training:
        lines += ["## How these weights were made", "",
                  f"`{training.get('command')}` ({training.get('seconds', 0) / 60:.0f} min, {training.get('threads')} "
                  f"thread(s), {training.get('date')}; phantoms simulated once and cached under `$INTUS_HIT_CACHE`). "
                  "The no-shape-code baseline below: the same command with `--option use_shape=false`.", ""]
    lines += [CARD_SECTION, "",
             f"{num['phantoms']} phantoms of seed {num['seed']} (4 x 4 x 10 mm MRI, known bodies as fits), "
             f"`benchmarks/hit_tissues.py` on {result['date'][:10]} (`benchmarks/results/hit_tissues.json`, "
             f"commit {result['machine'].get('commit')}):", "",
             "| method | Dice BT | BT (long bones + hip only) | LT | SAT | IMVAT | tissue-fraction error (pp, mean of 4) |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for m, s in num["summary"].items():
        d = s["dice_mean"]
        cells = [f"{d[k]:.2f}" if d.get(k) is not None else "-" for k in ("BT", "BT_long_hip", "LT", "SAT", "IMVAT")]
        lines.append(f"| {METHOD_NAMES.get(m, m)} | " + " | ".join(cells) + f" | {s['fraction_error_pp_mean_all']:.2f} |")
    t = num["inference_mri_grid"]
    lines += ["", f"Inference on the MRI grid: median {t['seconds_median']:.1f} s, p95 {t['seconds_p95']:.1f} s, "
              f"peak traced memory {t['peak_traced_memory_mib_median']:.0f} MiB ({t['threads']} thread(s), "
              f"load average {result['machine'].get('load_average_1min')} at the end, on a shared "
              f"{result['machine'].get('cores')}-core machine)."]
    for r in num.get("inference_2mm_grid", []):
        lines.append(f"2 mm grid around the whole body ({r['phantom']}, {r['evaluated_points']} points evaluated of "
                     f"{r['voxels']} voxels): {r['seconds']:.0f} s ({t['threads']} thread(s); network "
                     f"{r['seconds_network']:.0f} s, canonical map {r['seconds_canonical']:.0f} s, meshes "
                     f"{r['seconds_meshes']:.0f} s).")
    return "\n".join(lines) + "\n"


def update_card(card: Path, result: dict) -> None:
    """Replace (or append) :data:`CARD_SECTION` in ``card`` and refresh its hash in the
    ``model_card.json`` beside it."""
    import json

    from intus.engine.atomic import sha256_file, write_text_atomic

    text = card.read_text() if card.is_file() else ""
    head = text.split("## How these weights were made")[0].split(CARD_SECTION)[0].rstrip("\n")
    meta = card.parent / "model_card.json"
    m = json.loads(meta.read_text()) if meta.is_file() else None
    write_text_atomic(card, (head + "\n\n" if head else "") + card_section(result, m))
    if m is not None:
        if card.name in m.get("files", {}):
            m["files"][card.name] = {"bytes": card.stat().st_size, "sha256": sha256_file(card)}
            write_text_atomic(meta, json.dumps(m, indent=1, default=str) + "\n")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=202)
    ap.add_argument("--count", type=int, default=30)
    ap.add_argument("--model", type=Path, default=resources_dir() / "hit" / "hit_tissues.npz")
    ap.add_argument("--baseline", type=Path, required=True, help="the use_shape=false network (hit_tissues.npz)")
    ap.add_argument("--chance", type=Path, default=resources_dir() / "hit" / "chance.npz")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--mm-count", type=int, default=1)
    ap.add_argument("--no-classic", action="store_true", help="skip the classical segmentation")
    ap.add_argument("--card", type=Path, default=None,
                    help="model card (MODEL_CARD.md) whose benchmark section is rewritten at the end")
    args = ap.parse_args()

    import torch

    from intus.engine.segmentation.mri import segment_mri

    torch.set_num_threads(args.threads)
    net, base = load_model(args.model), load_model(args.baseline)
    chance = load_chance(args.chance)
    rows, times, peaks, mm = [], [], [], []
    t_start = time.perf_counter()
    for i in range(args.count):
        ex = phantom_example(args.seed, i)
        truth = ex.labels.array
        long_bt = ex.info["long_bones"]
        vox = float(np.prod(ex.labels.geometry.spacing))
        row: dict = {"phantom": ex.name, "sex": ex.sex, "bmi": ex.info["subject"].get("weight_kg", 0) /
                     (ex.info["subject"].get("stature_mm", 1) / 1000.0) ** 2,
                     "truth_fraction": volumes_and_fractions(truth, vox)[1]}
        tracemalloc.start()
        tracemalloc.reset_peak()
        t = time.perf_counter()
        pr = predict_tissues(net, ex.fit, ex.labels.geometry, ex.labels.shape, sex=ex.sex)
        times.append(time.perf_counter() - t)
        peaks.append(tracemalloc.get_traced_memory()[1] / 2 ** 20)
        tracemalloc.stop()
        row["hit"] = scores(pr.labels.array, truth, long_bt, vox)
        row["hit"]["seconds"] = times[-1]
        row["hit"]["evaluated_points"] = pr.info["evaluated_points"]
        pb = predict_tissues(base, ex.fit, ex.labels.geometry, ex.labels.shape, sex=ex.sex, meshes=False)
        row["no_shape_code"] = scores(pb.labels.array, truth, long_bt, vox)
        row["chance"] = scores(chance_labels(chance, ex.fit, ex.labels.geometry, ex.labels.shape, net.spec.canonical),
                               truth, long_bt, vox)
        if not args.no_classic:
            t = time.perf_counter()
            seg = segment_mri(ex.mri)
            row["mri_classic"] = scores(seg.array, truth, long_bt, vox)
            row["mri_classic"]["seconds"] = time.perf_counter() - t
        if i < args.mm_count:
            g, sh = mm_grid(ex.fit, 2.0)
            t = time.perf_counter()
            pm = predict_tissues(net, ex.fit, g, sh, sex=ex.sex, threads=args.threads)
            mm.append({"phantom": ex.name, "shape": list(sh), "seconds": time.perf_counter() - t,
                       "evaluated_points": pm.info["evaluated_points"], "voxels": int(np.prod(sh)),
                       "seconds_network": pm.info["seconds_network"], "seconds_canonical": pm.info["seconds_canonical"],
                       "seconds_meshes": pm.info["seconds_meshes"]})
            del pm
        rows.append(row)
        methods = ["hit", "no_shape_code", "chance"] + ([] if args.no_classic else ["mri_classic"])
        numbers = {
            "phantoms": len(rows), "seed": args.seed,
            "summary": {m: summary(rows, m) for m in methods},
            "inference_mri_grid": {"seconds_median": float(np.median(times)), "seconds_p95": float(np.percentile(times, 95)),
                                   "peak_traced_memory_mib_median": float(np.median(peaks)),
                                   "peak_traced_memory_mib_max": float(np.max(peaks)),
                                   "grid": "phantom MRI grid, 4 x 4 x 10 mm", "threads": args.threads},
            "inference_2mm_grid": mm,
            "load_average_1min_at_end": float(__import__("os").getloadavg()[0]),
            "notes": ["body fits = the phantoms' known bodies (not MRI fits)",
                      "labels and training data come from the same phantom generator: an upper bound for real scans",
                      "BT: the truth's BT is every bone; BT_long_hip scores only HIT's BT bones (long bones + hip)",
                      "timings on a shared 2-core machine (other jobs running; see load_average)"],
            "per_phantom": rows, "wall_seconds": time.perf_counter() - t_start,
        }
        result_path = write_result("hit_tissues", numbers, settings={k: str(v) for k, v in vars(args).items()})
        s = numbers["summary"]
        print(f"{ex.name}: " + "; ".join(f"{m} " + " ".join(f"{k} {v:.2f}" for k, v in s[m]["dice_mean"].items()
                                                          if v is not None) for m in methods), flush=True)
    if args.card is not None and rows:
        import json

        update_card(args.card, json.loads(Path(result_path).read_text()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
