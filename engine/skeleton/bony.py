"""Bony landmarks on the BSM bone meshes, defined once as vertex sets.

A bony landmark is ``p = sum_i w_i v_i`` over vertices ``v_i`` of one bone mesh of the BSM
(:func:`engine.skeleton.bsm.default_bsm`; the mesh's body frame, m), so it stays on that bone
for every scale and pose of the skeleton: :class:`~engine.skeleton.placement.SubjectSkeleton`
carries them (``bony``) and measures ANSUR II's bony dimensions on them
(:meth:`~engine.skeleton.placement.SubjectSkeleton.measurements_mm`). The sets ship in
``resources/skeleton/bony_landmarks.json``; they were chosen once, by geometry, on the
generic BSM in its rest pose (``q = 0``: upright, OpenSim axes +X anterior, +Y up, +Z right;
left-side rules mirror the lateral direction) with :func:`build_bony_landmarks`::

    python -m intus.engine.skeleton.bony build [--out resources/skeleton/bony_landmarks.json]

Surface landmarks (``kind = "surface"``) are single extreme vertices; the third metacarpal
head (``MCP3``, ``kind = "centre"``) is the mean of its distal vertex patch. ``ansur`` names
the ANSUR II landmark a point stands for (e.g. the lateral malleolus is the fibula's distal
lateral tip, ANSUR's *lateral malleolus*). Heights and breadths take different points where
ANSUR's do: the iliocristale (iliocristale height) is the crest's top midway between the ASIS
and the PSIS, the bicristale (bicristal breadth) the crest's lateral extreme; the calcaneus'
plantar point (``calcaneus_bottom``) rests on the heel pad.
"""
from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..errors import ModelError
from ..paths import resources_dir

BONY_JSON = resources_dir() / "skeleton" / "bony_landmarks.json"


@dataclass(frozen=True)
class BonyLandmark:
    """One landmark: ``sum(weights[i] * mesh.vertices[vertices[i]])`` of BSM mesh ``mesh``.
    ``end``: "proximal" / "distal" / "" where it lies along its bone, ``side``: "lateral",
    "medial", "anterior", "posterior", "superior" or "" (for the tests and the reader)."""

    name: str
    mesh: str
    vertices: tuple[int, ...]
    weights: tuple[float, ...]
    kind: str = "surface"
    end: str = ""
    side: str = ""
    ansur: str = ""
    rule: str = ""


#: name -> (ANSUR landmark, end, side) of the sided landmarks ("_r" / "_l" appended)
SIDED = {
    "ASIS": ("anterior superior iliac spine", "", "anterior"),
    "PSIS": ("posterior superior iliac spine", "", "posterior"),
    "iliocristale": ("iliocristale", "", "superior"),
    "bicristale": ("bicristal breadth point (lateral iliac crest)", "", "lateral"),
    "trochanter": ("greater trochanter (lateral)", "proximal", "lateral"),
    "trochanterion": ("trochanterion", "proximal", "superior"),
    "femoral_epicondyle_lat": ("lateral femoral epicondyle", "distal", "lateral"),
    "femoral_epicondyle_med": ("medial femoral epicondyle", "distal", "medial"),
    "tibiale": ("tibiale", "proximal", "medial"),
    "malleolus_lat": ("lateral malleolus", "distal", "lateral"),
    "malleolus_med": ("medial malleolus", "distal", "medial"),
    "heel": ("pternion", "", "posterior"),
    "calcaneus_bottom": ("calcaneal tuberosity, plantar (on the heel pad)", "", "inferior"),
    "toe": ("acropodion", "", "anterior"),
    "acromion": ("acromion", "", "lateral"),
    "humeral_epicondyle_lat": ("lateral humeral epicondyle", "distal", "lateral"),
    "humeral_epicondyle_med": ("medial humeral epicondyle", "distal", "medial"),
    "radiale": ("radiale", "proximal", "lateral"),
    "radial_styloid": ("stylion", "distal", ""),
    "ulnar_styloid": ("ulnar styloid", "distal", ""),
    "MCP3": ("third metacarpal head", "distal", ""),
}


def build_bony_landmarks(bsm: Any = None) -> list[BonyLandmark]:
    """The landmark rules applied to the BSM at ``q = 0`` (model frame; see the module docstring)."""
    import torch

    from .bsm import POSE_DOF, default_bsm

    bsm = bsm or default_bsm()
    q0 = torch.zeros(1, len(POSE_DOF), dtype=torch.float64)
    posed = {m.name: p[0].numpy() for m, p in zip(bsm.meshes, bsm.pose_meshes(q0))}
    out: list[BonyLandmark] = []

    def put(name: str, mesh: str, idx: int | NDArray, rule: str, kind: str = "surface") -> None:
        base = name.rsplit("_", 1)[0] if name[-2:] in ("_r", "_l") else name
        ansur, end, side = SIDED.get(base, ("vertex (top of the skull)", "", "superior"))
        vs = tuple(int(i) for i in np.sort(np.atleast_1d(idx)))
        out.append(BonyLandmark(name, mesh, vs, tuple([1.0 / len(vs)] * len(vs)), kind, end, side, ansur, rule))

    def out_index(name: str) -> int:
        return next(lm.vertices[0] for lm in out if lm.name == name)

    def pick(mesh: str, mask: NDArray, score: NDArray) -> int:
        cand = np.flatnonzero(mask)
        return int(cand[np.argmax(score[cand])])

    for s in ("r", "l"):
        sg = 1.0 if s == "r" else -1.0
        pel = posed[f"{s}_pelvis"]
        up = pel[:, 1] > 0.94
        put(f"ASIS_{s}", f"{s}_pelvis", pick("", up, pel[:, 0]), "most anterior pelvis vertex above y 0.94 m")
        put(f"PSIS_{s}", f"{s}_pelvis", pick("", up, -pel[:, 0]), "most posterior pelvis vertex above y 0.94 m")
        # ANSUR's iliocristale is the crest's highest point in the mid-axillary line (about
        # midway between the ASIS and the PSIS, over the hip); its bicristal breadth is taken
        # across the crests' lateral extremes: two points (the most lateral vertex lies ~60 mm
        # lower, near the ASIS: as the height landmark it put the crests 50 mm low)
        mid_ap = 0.5 * (pel[out_index(f"ASIS_{s}"), 0] + pel[out_index(f"PSIS_{s}"), 0])
        put(f"iliocristale_{s}", f"{s}_pelvis", pick("", np.abs(pel[:, 0] - mid_ap) < 0.025, pel[:, 1]),
            "highest pelvis vertex within 25 mm (A-P) of midway between the ASIS and the PSIS (iliac crest)")
        put(f"bicristale_{s}", f"{s}_pelvis", pick("", np.ones(len(pel), bool), sg * pel[:, 2]),
            "most lateral pelvis vertex (iliac crest)")
        fem = posed[f"{s}_femur"]
        prox = fem[:, 1] > 0.78
        gt = pick("", prox, sg * fem[:, 2])
        put(f"trochanter_{s}", f"{s}_femur", gt, "most lateral proximal femur vertex (y > 0.78 m)")
        band = prox & (sg * fem[:, 2] > sg * fem[gt, 2] - 0.012)
        put(f"trochanterion_{s}", f"{s}_femur", pick("", band, fem[:, 1]),
            "highest vertex of the greater trochanter (within 12 mm of its lateral extreme)")
        dist = fem[:, 1] < 0.5
        put(f"femoral_epicondyle_lat_{s}", f"{s}_femur", pick("", dist, sg * fem[:, 2]),
            "most lateral distal femur vertex")
        put(f"femoral_epicondyle_med_{s}", f"{s}_femur", pick("", dist, -sg * fem[:, 2]),
            "most medial distal femur vertex")
        tib = posed[f"{s}_tibia"]
        prox = tib[:, 1] > 0.39
        band = prox & (sg * tib[:, 2] < (sg * tib[prox, 2]).min() + 0.01)
        put(f"tibiale_{s}", f"{s}_tibia", pick("", band, tib[:, 1]),
            "highest vertex of the medial tibial condyle's rim (within 10 mm of the medial extreme)")
        fib = posed[f"{s}_fibula"]
        # the malleolus is the fibula below the ankle joint line (the talar dome): the distal
        # fibula's most lateral vertex overall lay above it on the shaft's flare (73 mm up on
        # the generic bone), 7 mm higher than the malleolus' own lateral extreme
        dome = float(posed[f"{s}_talus"][:, 1].max())
        put(f"malleolus_lat_{s}", f"{s}_fibula", pick("", fib[:, 1] < dome, sg * fib[:, 2]),
            "most lateral fibula vertex below the top of the talus (lateral malleolus)")
        put(f"malleolus_med_{s}", f"{s}_tibia", pick("", tib[:, 1] < 0.15, -sg * tib[:, 2]),
            "most medial distal tibia vertex (y < 0.15 m)")
        foot = posed[f"{s}_foot"]
        put(f"heel_{s}", f"{s}_foot", pick("", np.ones(len(foot), bool), -foot[:, 0]), "most posterior calcaneus vertex")
        put(f"calcaneus_bottom_{s}", f"{s}_foot", pick("", foot[:, 0] < foot[:, 0].min() + 0.05, -foot[:, 1]),
            "lowest vertex of the calcaneus' posterior 50 mm (its tuberosity, on the heel pad)")
        toes = posed[f"{s}_bofoot"]
        put(f"toe_{s}", f"{s}_bofoot", pick("", np.ones(len(toes), bool), toes[:, 0]), "most anterior toe vertex")
        sc = posed[f"scapula_{s}"]
        put(f"acromion_{s}", f"scapula_{s}", pick("", np.ones(len(sc), bool), sg * sc[:, 2]),
            "most lateral scapula vertex (acromion)")
        hum = posed[f"humerus_{s}v"]
        low = hum[:, 1] < 1.12
        put(f"humeral_epicondyle_lat_{s}", f"humerus_{s}v", pick("", low, sg * hum[:, 2]),
            "most lateral distal humerus vertex")
        put(f"humeral_epicondyle_med_{s}", f"humerus_{s}v", pick("", low, -sg * hum[:, 2]),
            "most medial distal humerus vertex")
        rad = posed[f"radius_{s}v"]
        top = rad[:, 1] > rad[:, 1].max() - 0.015
        put(f"radiale_{s}", f"radius_{s}v", pick("", top, sg * rad[:, 2]),
            "most lateral vertex of the radial head (top 15 mm)")
        put(f"radial_styloid_{s}", f"radius_{s}v", pick("", np.ones(len(rad), bool), -rad[:, 1]),
            "lowest radius vertex (radial styloid)")
        uln = posed[f"ulna_{s}v"]
        put(f"ulnar_styloid_{s}", f"ulna_{s}v", pick("", np.ones(len(uln), bool), -uln[:, 1]),
            "lowest ulna vertex (ulnar styloid)")
        m3 = posed[f"metacarpal3_{s}vs"]
        end = m3[np.argmin(m3[:, 1])]
        put(f"MCP3_{s}", f"metacarpal3_{s}vs", np.flatnonzero(np.linalg.norm(m3 - end, axis=1) < 0.008),
            "mean of the third metacarpal's vertices within 8 mm of its distal tip", kind="centre")
    skull = posed["hat_skull"]
    put("skull_top", "hat_skull", int(np.argmax(skull[:, 1])), "highest skull vertex")
    return out


def to_json(landmarks: list[BonyLandmark], bsm: Any = None) -> dict[str, Any]:
    from .bsm import default_bsm

    bsm = bsm or default_bsm()
    n = {m.name: len(m.vertices) for m in bsm.meshes}
    return {"model": "BSM (Rajagopal 2015 bones)", "frame": "bone mesh body frame, m",
            "mesh_vertices": {lm.mesh: n[lm.mesh] for lm in landmarks},
            "landmarks": [{"name": lm.name, "mesh": lm.mesh, "vertices": list(lm.vertices),
                           "weights": list(lm.weights), "kind": lm.kind, "end": lm.end, "side": lm.side,
                           "ansur": lm.ansur, "rule": lm.rule} for lm in landmarks]}


@lru_cache(maxsize=2)
def load_bony_landmarks(path: str | None = None) -> tuple[BonyLandmark, ...]:
    """The shipped bony landmarks (or those at ``path``), cached."""
    p = Path(path) if path else BONY_JSON
    try:
        d = json.loads(p.read_text())
    except (OSError, ValueError) as e:
        raise ModelError(f"cannot read the bony landmarks {p}: {e} (rebuild: python -m "
                         "intus.engine.skeleton.bony build)") from e
    return tuple(BonyLandmark(x["name"], x["mesh"], tuple(x["vertices"]), tuple(x["weights"]), x["kind"],
                              x["end"], x["side"], x["ansur"], x["rule"]) for x in d["landmarks"])


def landmark_points(bsm: Any, landmarks: tuple[BonyLandmark, ...] | None = None
                    ) -> dict[str, tuple[str, NDArray[np.float64]]]:
    """``{name: (body, point in the body frame (m))}`` of the landmarks on ``bsm``'s meshes
    (``ModelError`` when a mesh is missing or has another vertex count than the sets')."""
    meshes = {m.name: m for m in bsm.meshes}
    out = {}
    for lm in landmarks or load_bony_landmarks():
        m = meshes.get(lm.mesh)
        if m is None or max(lm.vertices) >= len(m.vertices):
            raise ModelError(f"bony landmark {lm.name!r}: the skeleton has no matching mesh {lm.mesh!r}")
        out[lm.name] = (m.body, np.asarray(lm.weights) @ np.asarray(m.vertices, float)[list(lm.vertices)])
    return out


def _main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m intus.engine.skeleton.bony", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    b = sub.add_parser("build", help="pick the landmarks on the BSM meshes and write the JSON")
    b.add_argument("--out", default=str(BONY_JSON))
    args = ap.parse_args(argv)
    from ..atomic import write_text_atomic

    lms = build_bony_landmarks()
    write_text_atomic(args.out, json.dumps(to_json(lms), indent=1) + "\n")
    print(f"{len(lms)} bony landmarks written to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(_main())
