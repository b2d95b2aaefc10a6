"""Training HIT's tissue network (:mod:`engine.hit.network`): ``intus train hit``.

``intus train hit [STUDIES...] --out MODEL [--seed N] [--threads N] [--option KEY=VALUE]``

Data: the given studies (folders with a 3-D MRI, a tissue label map on its grid and a body
fit, :func:`engine.hit.data.study_example`), or by default a phantom cohort
(``phantoms=N`` phantoms of ``phantom_seed``, :func:`engine.hit.data.phantom_example`, their
truth label maps as labels and their known bodies as fits). ``holdout`` of them (the last
ones) are kept apart for the validation metrics.

Per study, ``points`` points are drawn (:func:`engine.hit.data.sample_points`: half near
class boundaries, deterministic from the seed and the study's position), mapped into the
body's canonical space (:func:`canonical_map`) and paired with the body's shape code
(:func:`shape_code`). The network is trained with class-weighted cross-entropy
(:func:`class_weights`: ``class_weighting`` ``p`` weighs class ``k`` by ``f_k ** -p`` of its
share ``f_k`` of the training points, so sparse IMVAT and thin BT are predicted at all;
"inverse_sqrt" is ``p`` 0.5, "none" plain cross-entropy; the default 0.375 was chosen on held-out
phantoms: 0.5 costs lean tissue, 0.25 predicts almost no IMVAT; the weights are recorded in the
model's header, ``training.class_weights``) by Adam (``lr``, cosine decay
over ``steps`` steps of ``batch`` points drawn from all studies; the batch of step ``s`` is
drawn from ``(seed, s)``, so a resumed run takes the same batches). Every ``checkpoint_every``
steps the state is written to ``MODEL/checkpoint.pt`` (tensors only, read back with
``torch.load(weights_only=True)``); a rerun with the same arguments resumes from it. The
model is ``MODEL/hit_tissues.npz`` (:meth:`~engine.hit.network.TissueNet.save`) plus
``MODEL/hit_tissues.json`` (its header, readable), ``metrics.json``; ``use_shape=false``
trains HIT's point-only network (the baseline).

Options (``--option``; the defaults are the shipped weights' configuration): ``phantoms`` (48),
``phantom_seed`` (101), ``holdout`` (4), ``points`` (80000 per study), ``steps`` (4000), ``batch`` (6144), ``lr`` (2e-3), ``code_noise`` (0.3: Gaussian jitter of each
point's normalised shape code during training, in code standard deviations), ``width``
(128), ``depth`` (4), ``frequencies`` (6), ``use_shape`` (true), ``checkpoint_every`` (250),
``studies`` (list of study folders; the CLI's positional STUDIES), ``canonical`` ("auto" =
"template", :func:`canonical_map`), ``class_weighting`` (0.375: an exponent ``p`` from 0 to 1, weights
``f_k ** -p``, :func:`class_weights`; "inverse_sqrt" = 0.5; "none" = 0, plain cross-entropy).
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch
from numpy.typing import NDArray

from ..atomic import write_text_atomic, write_with
from ..errors import InputError
from ..jobs import CancelToken, Progress, no_progress
from .data import Example, phantom_examples, sample_points, study_example
from .network import EXTRA_CODE, ModelSpec, TissueNet
from .prediction import CLASSES

MODEL_FILE = "hit_tissues.npz"
HEADER_FILE = "hit_tissues.json"
CHECKPOINT = "checkpoint.pt"

DEFAULTS: dict[str, Any] = dict(phantoms=48, phantom_seed=101, holdout=4, points=80000, steps=4000, batch=6144,
                                lr=2e-3, width=128, depth=4, frequencies=6, use_shape=True, checkpoint_every=250,
                                studies=None, canonical="auto", code_noise=0.3, class_weighting=0.375)


# -- canonical space ----------------------------------------------------------------------------------
class PelvisFrame:
    """The fallback canonical map: world LPS mm -> the body model's axes with the fitted
    pelvis joint at the origin (mm). A rigid map: it undoes where the body lies and how it
    is turned, not its pose or the table's compression."""

    name = "pelvis-frame"

    def __init__(self, origin_mm: NDArray, rotation: NDArray) -> None:
        self.origin = np.asarray(origin_mm, float).reshape(3)
        self.rotation = np.asarray(rotation, float).reshape(3, 3)

    @classmethod
    def from_fit(cls, fit: Any) -> "PelvisFrame":
        from ..body.anny_model import anny_model

        model = anny_model()
        joints = np.asarray(fit.joints, float)
        pelvis = joints[model.landmarks["pelvis"]] if len(joints) == model.num_joints else np.asarray(fit.vertices).mean(0)
        return cls(pelvis, np.asarray(fit.transform.rotation, float))

    def to_canonical(self, points: NDArray) -> NDArray[np.float64]:
        return (np.asarray(points, float) - self.origin) @ self.rotation

    def to_scan(self, points: NDArray) -> NDArray[np.float64]:
        return np.asarray(points, float) @ self.rotation.T + self.origin


class TemplateWarp:
    """Canonical space ``"template"``: the scan's points carried onto one template body, Anny's
    default shape in the phantoms' lying pose (:func:`engine.phantom.tissues.lying_pose`), by
    surface correspondence (every Anny body has the same vertices).

    A point ``x`` (in the :class:`PelvisFrame` of the fit) moves by the offsets of the ``k``
    nearest fitted-surface vertices to their template vertices, blended with weights
    ``1 / (d + soft_mm)^2``: ``x_t = x - sum w_i (s_i - t_i) / sum w_i``, ``s_i`` the fit's
    surface (its tight, table-pressed surface when the fit has one) and ``t_i`` the template's,
    both pelvis-centred. On the surface this is exact; inside, the offsets of the nearest
    skin stand for the tissue's motion (HIT's "unshaping" and decompression at once, without
    root finding). :meth:`to_scan` inverts it with the template's tree (approximately)."""

    name = "template"

    def __init__(self, frame: PelvisFrame, sites: NDArray, template: NDArray, k: int = 16, soft_mm: float = 10.0) -> None:
        from scipy.spatial import cKDTree

        self.frame = frame
        self.sites = np.asarray(sites, float)
        self.template = np.asarray(template, float)
        self.offsets = self.sites - self.template
        self.k, self.soft = int(k), float(soft_mm)
        self._tree = cKDTree(self.sites)
        self._ttree = cKDTree(self.template)

    @classmethod
    def from_fit(cls, fit: Any) -> "TemplateWarp":
        import torch

        from ..body.anny_model import anny_model
        from ..body.model import cpu_fit_mode
        from ..phantom.tissues import lying_pose

        model = anny_model()
        frame = PelvisFrame.from_fit(fit)
        surface = np.asarray(getattr(fit, "tight_vertices", None) if getattr(fit, "tight_vertices", None) is not None
                             else fit.vertices, float)
        if surface.shape != (model.num_vertices, 3):
            raise InputError(f"the HIT template map needs a fit with the Anny body's {model.num_vertices} vertices, "
                             f"this one has {len(surface)}")
        with cpu_fit_mode(1), torch.no_grad():
            out = model(model.default_shape(), lying_pose(model))
        tv = out.vertices[0].double().numpy()
        tv = (tv - out.joints[0, model.landmarks["pelvis"]].double().numpy()) @ np.asarray(model.native_transform.rotation)
        return cls(frame, frame.to_canonical(surface), tv)

    def _blend(self, tree: Any, x: NDArray) -> NDArray[np.float64]:
        out = np.empty_like(x)
        for s in range(0, len(x), 131072):
            d, i = tree.query(x[s:s + 131072], k=self.k, workers=-1)
            w = 1.0 / (d + self.soft) ** 2
            out[s:s + 131072] = np.einsum("pk,pkc->pc", w, self.offsets[i]) / w.sum(1, keepdims=True)
        return out

    def to_canonical(self, points: NDArray) -> NDArray[np.float64]:
        x = self.frame.to_canonical(points)
        return x - self._blend(self._tree, x)

    def to_scan(self, points: NDArray) -> NDArray[np.float64]:
        x = np.asarray(points, float)
        return self.frame.to_scan(x + self._blend(self._ttree, x))


def hitmap_available() -> bool:
    """Whether HIT-MAP's canonical map (:mod:`engine.hit.canonical`) is installed."""
    try:
        from .canonical import CanonicalMap  # noqa: F401
    except ImportError:
        return False
    return True


def canonical_map(fit: Any, kind: str = "auto") -> Any:
    """The scan <-> canonical map of a fitted body: ``kind`` ``"template"`` (:class:`TemplateWarp`,
    the default), ``"anny-rest"`` (the body model's rest pose for that shape,
    :class:`engine.hit.canonical.CanonicalMap`), ``"pelvis-frame"`` (:class:`PelvisFrame`)
    or ``"auto"`` (:data:`DEFAULT_CANONICAL`).
    The object has ``.name``, ``.to_canonical(points)`` and ``.to_scan(points)`` (mm)."""
    kind = canonical_name(kind)
    if kind == "template":
        return TemplateWarp.from_fit(fit)
    if kind == "pelvis-frame":
        return PelvisFrame.from_fit(fit)
    if kind == "anny-rest":
        from .canonical import CanonicalMap

        m = CanonicalMap.from_fit(fit)
        if not hasattr(m, "name"):
            try:
                m.name = "anny-rest"
            except AttributeError:
                pass
        return m
    raise InputError(f"unknown canonical space {kind!r} (anny-rest, pelvis-frame)")


#: the canonical space ``"auto"`` means
DEFAULT_CANONICAL = "template"


def canonical_name(kind: str) -> str:
    """``kind`` with ``"auto"`` resolved (:data:`DEFAULT_CANONICAL`)."""
    return DEFAULT_CANONICAL if kind == "auto" else kind


# -- shape code ---------------------------------------------------------------------------------------
def code_names(model: Any = None) -> tuple[str, ...]:
    """The shape-code entries: the body model's shape parameters, then :data:`EXTRA_CODE`."""
    from ..body.anny_model import anny_model

    model = model or anny_model()
    return tuple(model.shape_names) + EXTRA_CODE


def shape_code(fit: Any, sex: str | None = None, names: Sequence[str] | None = None) -> NDArray[np.float64]:
    """The fitted body's shape code: its shape parameters (in ``names`` order; missing ones at
    the model's default), ``sex_male`` (1 male, 0 female; the fit's ``gender`` parameter when
    ``sex`` is unknown), ``age_years`` (from Anny's ``age``) and ``bmi`` (kg/m^2: the fitted
    surface's volume x 985 kg/m^3 over its length along z squared)."""
    from ..body.anny_model import anny_model, years_from_anny_age
    from ..body.measure import mass_kg, stature_mm, volume_mm3

    model = anny_model()
    names = tuple(names or code_names(model))
    defaults = dict(zip(model.shape_names, model.shape_default.tolist()))
    shape = {**defaults, **{k: float(v) for k, v in fit.shape.items()}}
    verts = np.asarray(fit.vertices, float)
    stature = stature_mm(verts)
    bmi = mass_kg(volume_mm3(verts, fit.faces)) / (stature / 1000.0) ** 2
    s = str(sex or "").upper()[:1]
    extra = {"sex_male": 1.0 if s == "M" else 0.0 if s == "F" else float(shape.get("gender", 0.5) > 0.5),
             "age_years": years_from_anny_age(shape.get("age", 0.5)), "bmi": float(bmi)}
    out = []
    for n in names:
        if n in extra:
            out.append(extra[n])
        elif n in shape:
            out.append(shape[n])
        else:
            raise InputError(f"the HIT model's shape code needs {n!r}, which this body model does not have")
    return np.asarray(out, float)


# -- the training set ------------------------------------------------------------------------------------
@dataclass
class PointSet:
    """Training points of several bodies: canonical points (P, 3) mm, classes (P,), the
    body of each point (P,) and the bodies' raw shape codes (B, C)."""

    points: NDArray[np.float32]
    classes: NDArray[np.int64]
    body: NDArray[np.int64]
    codes: NDArray[np.float32]


def point_set(examples: Sequence[Example], points: int, seed: int, canonical: str = "auto",
              names: Sequence[str] | None = None, progress: Progress | None = None,
              cancel: CancelToken | None = None) -> PointSet:
    """:func:`sample_points` of every example mapped to canonical space (module docstring)."""
    progress = progress or no_progress()
    cancel = cancel or CancelToken()
    names = tuple(names or code_names())
    pts, cls, body, codes = [], [], [], []
    for b, ex in enumerate(examples):
        cancel.raise_if_cancelled()
        progress(b / max(len(examples), 1), f"sampling {ex.name}")
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), b, 0x4849]))
        world, c = sample_points(ex.labels, points, rng)
        pts.append(canonical_map(ex.fit, canonical).to_canonical(world).astype(np.float32))
        cls.append(c.astype(np.int64))
        body.append(np.full(len(c), b, np.int64))
        codes.append(shape_code(ex.fit, ex.sex, names))
    return PointSet(np.concatenate(pts), np.concatenate(cls), np.concatenate(body),
                    np.asarray(codes, np.float32).reshape(len(examples), len(names)))


#: smallest standard deviation of a shape-code entry used to normalise it (shape parameters 0.05)
CODE_FLOOR = {"sex_male": 0.5, "age_years": 5.0, "bmi": 2.0}


def make_spec(ps: PointSet, names: Sequence[str], canonical: str, **opts: Any) -> ModelSpec:
    """The model header: normalisations from the training points (centre = midpoint of the
    body's box, scale = half its largest extent) and codes (mean, std; std 1 where constant)."""
    inside = ps.points[ps.classes > 0] if np.any(ps.classes > 0) else ps.points
    lo, hi = np.percentile(inside, 0.5, axis=0), np.percentile(inside, 99.5, axis=0)
    mean = ps.codes.mean(0) if len(ps.codes) else np.zeros(len(names))
    std = ps.codes.std(0) if len(ps.codes) > 1 else np.zeros(len(names))
    # floors: a few training bodies must not make a small difference of a new body look huge
    floor = np.array([CODE_FLOOR.get(n, 0.05) for n in names])
    std = np.maximum(std, floor)
    return ModelSpec(frequencies=int(opts["frequencies"]), width=int(opts["width"]), depth=int(opts["depth"]),
                     use_shape=bool(opts["use_shape"]), code_names=tuple(names),
                     code_mean=tuple(float(x) for x in mean), code_std=tuple(float(x) for x in std),
                     centre_mm=tuple(float(x) for x in 0.5 * (lo + hi)), scale_mm=float(0.5 * np.max(hi - lo)),
                     canonical=canonical)


def chance_occupancy(ps: PointSet, cell_mm: float = 20.0) -> dict[str, Any]:
    """The chance baseline: the training set's class frequencies per ``cell_mm`` cell of
    canonical space (``{"origin", "cell_mm", "shape", "probabilities" (K, nz, ny, nx)}``)."""
    lo = ps.points.min(0) - cell_mm
    idx = np.floor((ps.points - lo) / cell_mm).astype(np.int64)
    shape = idx.max(0) + 1
    flat = np.ravel_multi_index(idx.T, shape)
    k = len(CLASSES)
    counts = np.zeros((k, int(np.prod(shape))), np.float64)
    np.add.at(counts, (ps.classes, flat), 1.0)
    tot = counts.sum(0, keepdims=True)
    prior = np.bincount(ps.classes, minlength=k) / len(ps.classes)
    p = np.where(tot > 0, counts / np.maximum(tot, 1), prior[:, None])
    return {"origin": lo, "cell_mm": cell_mm, "shape": shape, "probabilities": p.reshape(k, *shape).astype(np.float32)}


def chance_probabilities(chance: Mapping[str, Any], points: NDArray) -> NDArray[np.float32]:
    """The chance baseline's class probabilities (P, K) at canonical points (mm); outside its
    box: E."""
    idx = np.floor((np.asarray(points) - chance["origin"]) / chance["cell_mm"]).astype(np.int64)
    shape = np.asarray(chance["shape"])
    ok = np.all((idx >= 0) & (idx < shape), axis=1)
    p = np.zeros((len(idx), chance["probabilities"].shape[0]), np.float32)
    p[~ok, 0] = 1.0
    i = idx[ok]
    p[ok] = chance["probabilities"][:, i[:, 0], i[:, 1], i[:, 2]].T
    return p


# -- training ---------------------------------------------------------------------------------------------
def class_weight_power(kind: Any) -> float:
    """The exponent ``p`` of a ``class_weighting`` value: "inverse_sqrt" 0.5, "none" 0, or a
    number in [0, 1] (e.g. 0.25, milder than the square root; 1 = inverse frequency)."""
    if kind in ("inverse_sqrt", "none"):
        return 0.5 if kind == "inverse_sqrt" else 0.0
    try:
        p = float(kind)
    except (TypeError, ValueError):
        p = float("nan")
    if not 0.0 <= p <= 1.0:  # also NaN
        raise InputError(f"unknown class_weighting {kind!r} (inverse_sqrt, none, or an exponent from 0 to 1 "
                         "such as 0.25)")
    return p


def class_weights(classes: NDArray, kind: Any = "inverse_sqrt", k: int = len(CLASSES)) -> NDArray[np.float64]:
    """Cross-entropy weight per class from the training points' classes: ``w_k = f_k ** -p``
    (``f_k`` the class's share of the points, ``p`` = :func:`class_weight_power` of ``kind``:
    "inverse_sqrt" ``1 / sqrt(f_k)``, a number such as 0.25 milder; a class absent from the
    points gets the largest weight of the present ones), scaled so that the point-averaged
    weight ``sum_k f_k w_k`` is 1 (the loss keeps its scale); "none" (``p`` 0): all 1."""
    p = class_weight_power(kind)
    if p == 0.0:
        return np.ones(k)
    f = np.bincount(np.asarray(classes, np.int64), minlength=k)[:k] / max(len(classes), 1)
    w = np.zeros(k)
    w[f > 0] = f[f > 0] ** -p
    w[f == 0] = w.max() if np.any(f > 0) else 1.0
    return w / max(float((f * w).sum()), 1e-12) if np.any(f > 0) else w


def _batch(ps: PointSet, seed: int, step: int, size: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(step), 0x42]))
    i = rng.integers(0, len(ps.classes), size)
    return (torch.from_numpy(ps.points[i]), torch.from_numpy(ps.codes[ps.body[i]]), torch.from_numpy(ps.classes[i]))


def fit_network(ps: PointSet, spec: ModelSpec, *, steps: int, batch: int, lr: float, seed: int,
                checkpoint: Path | None = None, checkpoint_every: int = 250, code_noise: float = 0.3,
                weights: Sequence[float] | None = None,
                progress: Progress | None = None, cancel: CancelToken | None = None) -> tuple[TissueNet, dict[str, Any]]:
    """Train a :class:`TissueNet` of ``spec`` on ``ps`` (module docstring) with cross-entropy
    weighted per class by ``weights`` (:func:`class_weights`; None: unweighted); resumes from
    ``checkpoint`` when it holds a run of the same spec. Returns (net, history)."""
    progress = progress or no_progress()
    cancel = cancel or CancelToken()
    torch.manual_seed(int(seed))
    net = TissueNet(spec)
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 0.5 * (1 + math.cos(math.pi * min(s, steps) / steps)))
    start, losses = 0, []
    sig = json.dumps({**spec.to_dict(), "training": {}, "steps": steps, "batch": batch, "lr": lr, "seed": seed,
                      "code_noise": code_noise, "class_weights": None if weights is None else [float(w) for w in weights],
                      "n": int(len(ps.classes))}, sort_keys=True)
    if checkpoint is not None and checkpoint.is_file():
        state = torch.load(checkpoint, weights_only=True)
        if bytes(state["signature"].numpy().tobytes()).decode() == sig:
            net.load_state_dict(state["net"])
            opt.load_state_dict(state["opt"])
            sched.load_state_dict(state["sched"])
            start = int(state["step"])
            losses = state["losses"].tolist()
            progress(start / steps, f"resumed from {checkpoint.name} at step {start}")

    def save(step: int) -> None:
        if checkpoint is None:
            return
        state = {"net": net.state_dict(), "opt": opt.state_dict(), "sched": sched.state_dict(), "step": step,
                 "losses": torch.tensor(losses, dtype=torch.float64),
                 "signature": torch.frombuffer(bytearray(sig.encode()), dtype=torch.uint8)}
        write_with(checkpoint, lambda tmp: torch.save(state, tmp))

    net.train()
    t0 = time.perf_counter()
    loss_fn = torch.nn.CrossEntropyLoss(weight=None if weights is None else torch.tensor(weights, dtype=torch.float32))
    for step in range(start, steps):
        cancel.raise_if_cancelled()
        x, z, y = _batch(ps, seed, step, batch)
        if spec.use_shape and code_noise > 0:  # per-body code jitter: few bodies must not be memorised
            g = torch.Generator().manual_seed(int(seed) * 1_000_003 + step)
            z = z + net.code_std * code_noise * torch.randn(z.shape, generator=g)
        loss = loss_fn(net(x, z if spec.use_shape else None), y)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
        if (step + 1) % 50 == 0 or step + 1 == steps:
            recent = float(np.mean(losses[-50:]))
            rate = (step + 1 - start) / max(time.perf_counter() - t0, 1e-9)
            progress((step + 1) / steps, f"step {step + 1}/{steps}: loss {recent:.4f} ({rate:.1f} steps/s)")
        if checkpoint is not None and (step + 1) % checkpoint_every == 0 and step + 1 < steps:
            save(step + 1)
    net.eval()
    if checkpoint is not None and checkpoint.is_file():
        checkpoint.unlink()
    return net, {"final_loss": float(np.mean(losses[-50:])) if losses else None, "steps": steps,
                 "resumed_at": start, "seconds": time.perf_counter() - t0}


def dice(pred: NDArray, truth: NDArray, k: int, mask: NDArray | None = None) -> float | None:
    """Dice of class ``k`` (None when absent from both); ``mask``: where to score."""
    p, t = pred == k, truth == k
    if mask is not None:
        p, t = p & mask, t & mask
    s = int(p.sum()) + int(t.sum())
    return None if s == 0 else 2.0 * int((p & t).sum()) / s


def point_metrics(net: TissueNet, ps: PointSet, chance: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Per-class Dice and accuracy of the network (and the chance baseline) on a point set."""
    prob = np.concatenate([net.probabilities(ps.points[ps.body == b], ps.codes[b] if net.spec.use_shape else None)
                           for b in np.unique(ps.body)])
    order = np.argsort(ps.body, kind="stable")
    y = ps.classes[order]
    pred = prob.argmax(1)
    out: dict[str, Any] = {"points": int(len(y)), "accuracy": float((pred == y).mean()),
                           "dice": {n: dice(pred, y, k) for k, n in enumerate(CLASSES) if k}}
    if chance is not None:
        cp = chance_probabilities(chance, ps.points[order]).argmax(1)
        out["chance_dice"] = {n: dice(cp, y, k) for k, n in enumerate(CLASSES) if k}
    return out


def load_examples(opts: Mapping[str, Any], progress: Progress, cancel: CancelToken) -> tuple[list[Example], dict]:
    """The training studies (``studies``) or the default phantom cohort."""
    studies = opts.get("studies")
    if studies:
        if isinstance(studies, (str, Path)):
            studies = [studies]
        exs = []
        for n, s in enumerate(studies):
            exs.append(study_example(Path(s), progress=progress.sub(n / len(studies), (n + 1) / len(studies)),
                                     cancel=cancel))
        return exs, {"studies": [str(s) for s in studies]}
    n, seed = int(opts["phantoms"]), int(opts["phantom_seed"])
    exs = phantom_examples(seed, range(n), progress, cancel)
    return exs, {"phantoms": n, "phantom_seed": seed,
                 "phantom_settings": "intus.engine.hit.data.PHANTOM_SETTINGS (4 x 4 x 10 mm MRI)"}


def train_hit(out: Path, data: Path | None = None, seed: int = 0, threads: int = 1, progress: Progress | None = None,
              cancel: CancelToken | None = None, **options: Any) -> dict[str, Any]:
    """HIT tissue network (module docstring): writes ``hit_tissues.npz`` / ``.json``,
    ``chance.npz`` and ``metrics.json`` into ``out``; returns the metrics."""
    progress = progress or no_progress()
    cancel = cancel or CancelToken()
    unknown = set(options) - set(DEFAULTS)
    if unknown:
        raise InputError(f"unknown hit trainer option(s): {', '.join(sorted(unknown))} "
                         f"(known: {', '.join(sorted(DEFAULTS))})")
    opts = {**DEFAULTS, **options}
    if data is not None and not opts.get("studies"):
        opts["studies"] = [data]
    out = Path(out)
    examples, data_info = load_examples(opts, progress.sub(0.0, 0.25), cancel)
    hold = min(int(opts["holdout"]), max(len(examples) - 1, 0)) if not opts.get("studies") else 0
    train_ex, val_ex = examples[:len(examples) - hold], examples[len(examples) - hold:]
    if not train_ex:
        raise InputError("HIT training needs at least one study")
    canonical = canonical_name(str(opts["canonical"]))
    names = code_names()
    ps = point_set(train_ex, int(opts["points"]), seed, canonical, names, progress.sub(0.25, 0.3), cancel)
    spec = make_spec(ps, names, canonical, **{k: opts[k] for k in ("frequencies", "width", "depth", "use_shape")})
    weights = class_weights(ps.classes, str(opts["class_weighting"]))
    spec.training = {"data": data_info, "train": [e.name for e in train_ex], "validation": [e.name for e in val_ex],
                     "seed": seed, "threads": threads, "points_per_study": int(opts["points"]),
                     "steps": int(opts["steps"]), "batch": int(opts["batch"]), "lr": float(opts["lr"]),
                     "class_weighting": str(opts["class_weighting"]),
                     "class_weights": {n: float(w) for n, w in zip(CLASSES, weights)}}
    net, hist = fit_network(ps, spec, steps=int(opts["steps"]), batch=int(opts["batch"]), lr=float(opts["lr"]),
                            seed=seed, checkpoint=out / CHECKPOINT, checkpoint_every=int(opts["checkpoint_every"]),
                            code_noise=float(opts["code_noise"]),
                            weights=None if class_weight_power(opts["class_weighting"]) == 0 else weights.tolist(),
                            progress=progress.sub(0.3, 0.95), cancel=cancel)
    net.save(out / MODEL_FILE)
    write_text_atomic(out / HEADER_FILE, json.dumps(spec.to_dict(), indent=1) + "\n")
    chance = chance_occupancy(ps)
    write_with(out / "chance.npz", lambda tmp: _savez(tmp, chance))
    metrics: dict[str, Any] = {"classes": list(CLASSES), "canonical": canonical, "use_shape": spec.use_shape,
                               "train_subjects": len(train_ex), "validation_subjects": len(val_ex),
                               "train_points": int(len(ps.classes)),
                               "class_weights": spec.training["class_weights"], **hist}
    if val_ex:
        progress(0.96, "validation")
        vs = point_set(val_ex, min(int(opts["points"]), 20000), seed + 1, canonical, names)
        metrics["validation_points"] = point_metrics(net, vs, chance)
    write_text_atomic(out / "metrics.json", json.dumps(metrics, indent=1, default=float) + "\n")
    write_text_atomic(out / "MODEL_CARD.md", model_card(metrics, spec))
    progress(1.0, f"HIT tissue network written to {out / MODEL_FILE}")
    return metrics


def _fmt(d: Mapping[str, Any] | None) -> str:
    return ", ".join(f"{k} {v:.3f}" if isinstance(v, float) else f"{k} -" for k, v in (d or {}).items())


def model_card(metrics: Mapping[str, Any], spec: ModelSpec) -> str:
    """``MODEL_CARD.md`` of a trained HIT tissue network: data, split, metrics, limits."""
    t = spec.training
    data = t.get("data", {})
    src = (f"{data['phantoms']} Intus phantoms of seed {data['phantom_seed']} ({data.get('phantom_settings', '')}); "
           "labels = the phantoms' truth tissue maps, body fits = the phantoms' known bodies"
           if "phantoms" in data else f"studies: {', '.join(data.get('studies', []))}")
    val = metrics.get("validation_points") or {}
    lines = [
        "# HIT tissue network (Intus): model card", "",
        f"- network: occupancy MLP {spec.depth} x {spec.width} (SiLU), Fourier encoding L = {spec.frequencies}, "
        + (f"FiLM + concatenated shape code ({', '.join(spec.code_names)})" if spec.use_shape
           else "no shape code (HIT's published design)"),
        f"- canonical space: `{spec.canonical}` (intus.engine.hit.train.canonical_map)",
        f"- data: {src}",
        f"- split: train {', '.join(t.get('train', []))}; validation {', '.join(t.get('validation', [])) or 'none'}",
        f"- training: {t.get('steps')} Adam steps of {t.get('batch')} points, lr {t.get('lr')} (cosine), "
        f"{t.get('points_per_study')} points per study (half near class boundaries), seed {t.get('seed')}, "
        f"{t.get('threads')} thread(s); final training loss {metrics.get('final_loss', float('nan')):.4f}",
        f"- loss: cross-entropy, class weighting `{t.get('class_weighting', 'none')}`"
        + (f" ({_fmt(t.get('class_weights'))})" if t.get("class_weights") else ""),
        "", "## Validation (points sampled like the training points, held-out subjects)", "",
        f"- network Dice: {_fmt(val.get('dice'))}",
        f"- chance Dice (training set's class frequencies per 20 mm cell of canonical space): {_fmt(val.get('chance_dice'))}",
        "- voxel Dice, tissue fractions and timings on held-out phantoms: `benchmarks/hit_tissues.py` "
        "(`benchmarks/results/hit_tissues.json`)",
        "", "## Limits", "",
        "- Phantom tissues are generated by rules from the body's shape (engine/phantom/tissues.py), so a network "
        "trained and scored on phantoms learns those rules: phantom Dice is an upper bound of what real scans give.",
        "- The phantoms' body fits are their known bodies (shape, lying pose, table surface), not MRI fits: "
        "an MRI fit's errors add to the prediction's on real scans.",
        "- BT follows the phantom truth (all bones) while HIT's BT is long bones + hip; IMVAT is sparse and "
        "scattered in the phantoms and predicted poorly; a stronger class weighting (exponent 0.5, "
        "`class_weighting=inverse_sqrt`) predicts more of it at the cost of lean tissue (and the tissue fractions).",
        "- Retrain on your own segmented scans: `intus train hit STUDY... --out MODEL`.", "",
        "## Why the default configuration", "", *DEFAULT_CHOICES, ""]
    return "\n".join(lines)


#: how the trainer's defaults were chosen (measured on 6 held-out phantoms of seed 303, never on
#: the benchmark's seed 202; 20 training phantoms, 2500 steps of 4096 points; voxel Dice)
DEFAULT_CHOICES = (
    "- Canonical space `template` rather than `anny-rest` (the body model's rest pose for the shape, the HIT "
    "issue's choice, `--option canonical=anny-rest`): at equal configuration anny-rest scored Dice BT 0.66 / "
    "LT 0.83 / SAT 0.83 / IMVAT 0.17 against template's 0.67 / 0.85 / 0.91 / 0.17, and its map makes "
    "inference about 3x slower.",
    "- Class weighting exponent 0.375 (weights `f_k ** -0.375`): 0.5 (`inverse_sqrt`) scored LT 0.85 and IMVAT "
    "0.17 with a tissue-fraction error of 2.4 pp, 0.375 LT 0.87, IMVAT 0.08, 1.35 pp, 0.25 LT 0.88, IMVAT 0.02, "
    "1.4 pp, none LT 0.88, IMVAT 0.00, 2.5 pp.",
    "- Fourier frequencies 6: 8 scored the same (within 0.005 Dice) and costs more.",
    "- Size (48 phantoms, 80000 points each, 4000 steps of 6144 points, 4 x 128): what fits in about 30 min "
    "of one thread on the shared 2-core machine, which leaves the network's inference cost unchanged.")


def _savez(tmp: Path, arrays: Mapping[str, Any]) -> None:
    with open(tmp, "wb") as fh:
        np.savez_compressed(fh, **{k: np.asarray(v) for k, v in arrays.items()})


def load_chance(path: str | Path) -> dict[str, Any]:
    """A chance baseline written by :func:`train_hit` (``chance.npz``)."""
    with np.load(path, allow_pickle=False) as z:
        return {"origin": z["origin"], "cell_mm": float(z["cell_mm"]), "shape": z["shape"],
                "probabilities": z["probabilities"]}


def _register() -> None:
    from ..paths import resources_dir
    from ..training import register_trainer

    register_trainer("hit", train_hit, title="HIT tissue network (phantom cohort or your segmented studies)",
                     data_help="a study folder (or pass several STUDIES); default: a phantom cohort",
                     default_out=lambda: resources_dir() / "hit")


_register()
