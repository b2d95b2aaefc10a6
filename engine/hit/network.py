"""HIT's tissue network: an occupancy MLP over the body's canonical space, conditioned on shape.

``f(x_c, z) -> logits over (E, BT, LT, SAT, IMVAT)`` (:data:`~engine.hit.prediction.CLASSES`)
where ``x_c`` is a point in the body's canonical space (mm, :mod:`engine.hit.canonical`) and
``z`` the **shape code** of the fitted body (:func:`shape_code`): its body-model shape
parameters (Anny phenotype) plus sex, age (years) and BMI (kg/m^2).

Architecture (:class:`TissueNet`): ``x_c`` is normalised (``(x_c - centre) / scale``, both
from the training set, stored with the model) and Fourier-encoded (:func:`fourier_features`:
``x, sin(2^l pi x), cos(2^l pi x)``, ``l = 0..L-1``); ``width`` wide ``depth`` hidden layers
with SiLU; the normalised shape code conditions every hidden layer by FiLM
(``h <- h * (1 + gamma(z)) + beta(z)``, gamma and beta linear in ``z``) and is concatenated
to the input. ``use_shape=False`` is HIT's published design (the released tissue network
takes only the point): the same network with no shape input, the baseline of
``benchmarks/hit_tissues.py``.

Weights are saved as a plain NPZ of float32 arrays (no pickle) plus a JSON header
(:class:`ModelSpec`): classes, encoding, layer sizes, shape-code names and normalisation.
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch
from numpy.typing import NDArray
from torch import nn

from ..atomic import write_with
from ..errors import InputError, ModelError
from .prediction import CLASSES

FORMAT = "intus-hit-tissue-net"
VERSION = 1
#: shape-code entries after the body model's shape parameters
EXTRA_CODE = ("sex_male", "age_years", "bmi")


@dataclass
class ModelSpec:
    """Everything but the weights: ``classes``; ``frequencies`` L of the Fourier encoding;
    ``width`` x ``depth`` hidden layers; ``use_shape`` (False: HIT's point-only network);
    ``code_names`` (shape-code entries) with ``code_mean`` / ``code_std`` (normalisation from
    the training set); ``centre_mm`` / ``scale_mm`` (canonical-point normalisation);
    ``canonical``: which canonical map the points were in (``"anny-rest"`` or
    ``"pelvis-frame"``); ``body_model``; ``training``: free-form facts (data, seed, steps)."""

    classes: tuple[str, ...] = CLASSES
    frequencies: int = 6
    width: int = 128
    depth: int = 4
    use_shape: bool = True
    code_names: tuple[str, ...] = ()
    code_mean: tuple[float, ...] = ()
    code_std: tuple[float, ...] = ()
    centre_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    scale_mm: float = 1000.0
    canonical: str = "anny-rest"
    body_model: str = "anny"
    training: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        return {"format": FORMAT, "version": VERSION, **json.loads(json.dumps(d, default=list))}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "ModelSpec":
        if d.get("format") != FORMAT:
            raise ModelError(f"not an Intus HIT tissue model (format {d.get('format')!r})")
        if int(d.get("version", 0)) > VERSION:
            raise ModelError(f"this HIT tissue model is version {d.get('version')}; this Intus reads up to {VERSION}")
        try:
            return cls(classes=tuple(d["classes"]), frequencies=int(d["frequencies"]), width=int(d["width"]),
                       depth=int(d["depth"]), use_shape=bool(d["use_shape"]), code_names=tuple(d["code_names"]),
                       code_mean=tuple(float(x) for x in d["code_mean"]),
                       code_std=tuple(float(x) for x in d["code_std"]),
                       centre_mm=tuple(float(x) for x in d["centre_mm"]), scale_mm=float(d["scale_mm"]),
                       canonical=str(d.get("canonical", "anny-rest")), body_model=str(d.get("body_model", "anny")),
                       training=dict(d.get("training", {})))
        except (KeyError, TypeError, ValueError) as e:
            raise ModelError(f"the HIT tissue model's header is incomplete ({type(e).__name__}: {e})") from e

    @property
    def code_size(self) -> int:
        return len(self.code_names) if self.use_shape else 0


def fourier_features(x: torch.Tensor, frequencies: int) -> torch.Tensor:
    """``(P, 3)`` normalised points -> ``(P, 3 + 6 L)``: ``x``, ``sin(2^l pi x)``,
    ``cos(2^l pi x)`` for ``l = 0 .. L-1``."""
    if frequencies <= 0:
        return x
    f = (2.0 ** torch.arange(frequencies, dtype=x.dtype, device=x.device)) * math.pi
    xf = (x[:, None, :] * f[None, :, None]).reshape(len(x), -1)
    return torch.cat([x, torch.sin(xf), torch.cos(xf)], dim=1)


class TissueNet(nn.Module):
    """The occupancy MLP (module docstring). ``forward(points_mm, codes)``: ``points_mm``
    (P, 3) canonical mm, ``codes`` (P, C) or (1, C) *raw* shape codes (normalised inside;
    ignored when ``spec.use_shape`` is False) -> logits (P, K)."""

    def __init__(self, spec: ModelSpec) -> None:
        super().__init__()
        self.spec = spec
        c = spec.code_size
        n_in = 3 + 6 * spec.frequencies + c
        self.inp = nn.Linear(n_in, spec.width)
        self.hidden = nn.ModuleList(nn.Linear(spec.width, spec.width) for _ in range(spec.depth - 1))
        self.film = nn.ModuleList(nn.Linear(c, 2 * spec.width) for _ in range(spec.depth)) if c else None
        self.out = nn.Linear(spec.width, len(spec.classes))
        self.act = nn.SiLU()
        self.register_buffer("centre", torch.tensor(spec.centre_mm, dtype=torch.float32))
        self.register_buffer("code_mean", torch.tensor(spec.code_mean or [0.0] * c, dtype=torch.float32))
        self.register_buffer("code_std", torch.tensor(spec.code_std or [1.0] * c, dtype=torch.float32))
        if self.film is not None:  # start as the identity modulation
            for lin in self.film:
                nn.init.zeros_(lin.weight)
                nn.init.zeros_(lin.bias)

    def normalise_code(self, codes: torch.Tensor) -> torch.Tensor:
        """Raw codes -> ``(code - mean) / std``, clipped to +-4 (a body far outside the
        training set is treated as the nearest edge of it)."""
        return ((codes - self.code_mean) / self.code_std).clamp(-4.0, 4.0)

    def forward(self, points_mm: torch.Tensor, codes: torch.Tensor | None = None) -> torch.Tensor:
        x = (points_mm - self.centre) / self.spec.scale_mm
        h = fourier_features(x, self.spec.frequencies)
        z = None
        if self.film is not None:
            if codes is None:
                raise InputError("this HIT tissue model needs the body's shape code")
            z = self.normalise_code(codes.to(points_mm.dtype))
            if z.shape[0] == 1:
                z = z.expand(len(h), -1)
            h = torch.cat([h, z], dim=1)
        layers = [self.inp, *self.hidden]
        for i, lin in enumerate(layers):
            h = lin(h)
            if z is not None:
                g, b = self.film[i](z).chunk(2, dim=1)
                h = h * (1.0 + g) + b
            h = self.act(h)
        return self.out(h)

    # -- files -----------------------------------------------------------------------------
    def save(self, path: str | Path) -> Path:
        """Write the model as one NPZ: float32 weight arrays + ``header`` (the spec as JSON
        text in a uint8 array; no pickled objects)."""
        path = Path(path)
        arrays = {k: v.detach().cpu().numpy().astype(np.float32) for k, v in self.state_dict().items()}
        header = np.frombuffer(json.dumps(self.spec.to_dict()).encode(), dtype=np.uint8)

        def write(tmp: Path) -> None:
            with open(tmp, "wb") as fh:
                np.savez(fh, header=header, **arrays)

        write_with(path, write)
        return path

    @classmethod
    def load(cls, path: str | Path) -> "TissueNet":
        """A model written by :meth:`save` (``ModelError`` naming the file when it is not one)."""
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except (OSError, ValueError) as e:
            raise ModelError(f"cannot read the HIT tissue model {path.name} ({e})") from e
        if "header" not in arrays:
            raise ModelError(f"{path.name} is not an Intus HIT tissue model (no header)")
        try:
            spec = ModelSpec.from_dict(json.loads(arrays.pop("header").tobytes().decode()))
        except (ValueError, UnicodeDecodeError) as e:
            raise ModelError(f"{path.name}: unreadable HIT model header ({e})") from e
        net = cls(spec)
        want = net.state_dict()
        if set(arrays) != set(want) or any(arrays[k].shape != tuple(want[k].shape) for k in want):
            raise ModelError(f"{path.name}: the weights do not match the HIT model header "
                             f"(width {spec.width}, depth {spec.depth}, {spec.code_size} shape-code entries)")
        net.load_state_dict({k: torch.from_numpy(np.asarray(v, np.float32)) for k, v in arrays.items()})
        net.eval()
        return net

    @torch.no_grad()
    def probabilities(self, points_mm: NDArray, code: NDArray | None, batch: int = 65536) -> NDArray[np.float32]:
        """Class probabilities (P, K) float32 of canonical points (P, 3) mm for one body's raw
        shape code (C,) (None for a point-only model), in batches of ``batch`` points."""
        pts = np.asarray(points_mm, np.float32).reshape(-1, 3)
        out = np.empty((len(pts), len(self.spec.classes)), np.float32)
        z = None if code is None or not self.spec.use_shape else torch.as_tensor(np.asarray(code, np.float32))[None]
        for s in range(0, len(pts), batch):
            logits = self(torch.from_numpy(pts[s:s + batch]), z)
            out[s:s + batch] = torch.softmax(logits, dim=1).numpy()
        return out
