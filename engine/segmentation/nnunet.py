"""Learned-segmenter slot: run a user-chosen nnU-Net v2 model folder on an image.

The optional package ``nnunetv2`` is needed (``pip install 'intus[nnunet]'``); it is
imported only when a prediction runs. A model folder is nnU-Net's training output folder
of one configuration (``Dataset123_Name/nnUNetTrainer__nnUNetPlans__3d_fullres``) with
``dataset.json``, ``plans.json`` and ``fold_N/checkpoint_final.pth``; the dataset folder
above it is accepted too when it holds exactly one such configuration.

The image reaches nnU-Net as its reader would give it: Intus arrays ``[k, j, i]`` are the
NIfTI voxel order transposed, which is what ``SimpleITKIO`` and ``NibabelIO`` produce for
a NIfTI file written from the same image; for a model trained with
``NibabelIOWithReorient`` the array is reoriented to RAS first and the result back.

A model folder runs no code of its own: nnU-Net's own reading of a checkpoint is an
unrestricted unpickling (a checkpoint is a pickle, which may name any function);
Intus reads them itself with ``weights_only=True`` (tensors, plain containers and the numpy
scalars / arrays of nnU-Net's training log, :func:`load_checkpoint`) and hands nnU-Net the
loaded dicts. The classes ``plans.json`` names for the network (nnU-Net imports and calls
them) must come from ``dynamic_network_architectures`` / ``nnunetv2`` (the network) and
``torch.nn`` / ``dynamic_network_architectures`` (its building blocks), and be classes.
"""
from __future__ import annotations

import contextlib
import json
import logging
import re
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np
from numpy.typing import NDArray

from ..errors import InputError, ModelError
from ..image import Image
from ..jobs import CancelToken, Job, Progress, no_progress
from ..labels import Label, LabelMap, LabelTable
from .provenance import make_provenance

log = logging.getLogger(__name__)

METHOD = "nnunet"
INSTALL_HINT = "install it with: pip install 'intus[nnunet]'"
CHECKPOINTS = ("checkpoint_final.pth", "checkpoint_best.pth")


@dataclass
class NnunetModel:
    """A validated nnU-Net v2 model folder."""

    folder: Path
    dataset: dict[str, Any]
    plans: dict[str, Any]
    folds: list[str]  # "0".."4" or "all", those with a checkpoint
    checkpoint: str
    table: LabelTable = field(default_factory=LabelTable)

    @property
    def channels(self) -> list[str]:
        ch = self.dataset.get("channel_names") or self.dataset.get("modality") or {"0": "image"}
        return [str(ch[k]) for k in sorted(ch, key=lambda s: int(s))]

    @property
    def reader(self) -> str:
        return str(self.plans.get("image_reader_writer", "SimpleITKIO"))


def label_table_from_dataset(dataset: dict[str, Any], path: Path | None = None) -> LabelTable:
    """The label table of an nnU-Net ``dataset.json`` (v2 ``{"name": value}``; region-based
    ``{"name": [values]}`` with ``regions_class_order``; v1 ``{"value": "name"}``).

    Background (value 0) is left out. Names matching the Intus tissue table (BT, LT, SAT,
    IMVAT, Skin) get its colours; others get distinct colours.
    """
    labels = dataset.get("labels")
    if not isinstance(labels, dict) or not labels:
        raise InputError("dataset.json has no 'labels' mapping", path)
    pairs: list[tuple[int, str]] = []
    try:
        if all(isinstance(v, str) for v in labels.values()):  # v1: {"1": "liver"}
            pairs = [(int(k), str(v)) for k, v in labels.items()]
        elif any(isinstance(v, (list, tuple)) for v in labels.values()):  # region-based
            order = dataset.get("regions_class_order")
            regions = [(k, v) for k, v in labels.items() if not (v == 0 or v == [0])]
            if not isinstance(order, list) or len(order) != len(regions):
                raise InputError("region-based dataset.json needs 'regions_class_order' with one "
                                 "value per region", path)
            pairs = [(int(o), str(k)) for (k, _), o in zip(regions, order)]
        else:
            pairs = [(int(v), str(k)) for k, v in labels.items()]
    except (TypeError, ValueError) as e:
        raise InputError(f"dataset.json 'labels' are not integer label values: {e}", path) from e
    pairs = sorted(p for p in pairs if p[0] != 0)
    bad = [v for v, _ in pairs if not 1 <= v <= 255]
    if bad:
        raise InputError(f"dataset.json label values {bad} do not fit a uint8 label map (1..255)", path)
    tissues = LabelTable.named("tissues")
    defaults = LabelTable.default_for([v for v, _ in pairs])
    out = []
    for v, name in pairs:
        try:
            color = tissues.by_name(name).color
        except KeyError:
            color = defaults.by_value(v).color  # type: ignore[union-attr]
        out.append(Label(v, name, color))
    return LabelTable(out)


def _read_json(path: Path) -> dict[str, Any]:
    try:
        d = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise InputError(f"cannot read {path.name}: {e}", path) from e
    if not isinstance(d, dict):
        raise InputError(f"{path.name} is not a JSON object", path)
    return d


def load_model_folder(folder: str | Path, checkpoint: str | None = None) -> NnunetModel:
    """Validate an nnU-Net v2 model folder (see the module docstring).

    Raises :class:`InputError` naming the folder and what is missing.
    """
    root = Path(folder)
    if not root.is_dir():
        raise InputError("nnU-Net model folder does not exist or is not a folder", root)

    def is_model(p: Path) -> bool:
        return (p / "dataset.json").is_file() and (p / "plans.json").is_file()

    if not is_model(root):
        subs = sorted(p for p in root.iterdir() if p.is_dir() and is_model(p))
        if len(subs) == 1:
            root = subs[0]
        elif len(subs) > 1:
            raise InputError("holds several nnU-Net configurations; choose one of "
                             + ", ".join(p.name for p in subs), root)
        else:
            missing = [n for n in ("dataset.json", "plans.json") if not (root / n).is_file()]
            raise InputError(f"not an nnU-Net v2 model folder: {' and '.join(missing)} missing", root)
    dataset = _read_json(root / "dataset.json")
    plans = _read_json(root / "plans.json")
    names = [checkpoint] if checkpoint else list(CHECKPOINTS)
    folds: list[str] = []
    used = ""
    for name in names:
        folds = sorted(p.name[5:] for p in root.glob("fold_*") if (p / name).is_file())
        if folds:
            used = name
            break
    if not folds:
        raise InputError(f"no trained fold: no fold_*/{' or '.join(names)} in the model folder", root)
    return NnunetModel(root, dataset, plans, folds, used, label_table_from_dataset(dataset, root / "dataset.json"))


def _import_predictor():
    try:
        from nnunetv2.inference.predict_from_raw_data import nnUNetPredictor  # type: ignore
    except ImportError as e:
        raise ModelError(f"nnU-Net v2 (package 'nnunetv2') is not installed; {INSTALL_HINT}") from e
    return nnUNetPredictor


#: packages whose classes plans.json may name: the network, and what it is built from
NETWORK_PACKAGES = ("dynamic_network_architectures.", "nnunetv2.")
BLOCK_PACKAGES = ("torch.nn.", "dynamic_network_architectures.")


def _checkpoint_globals() -> list[Any]:
    """What ``torch.load(weights_only=True)`` must also build for nnU-Net checkpoints: the
    numpy scalars and arrays of the training log (``logging``, ``_best_ema``), from the one
    model-file allow-list (:func:`engine.io.safe_pickle.allowed_globals`), and numpy's
    numeric / string dtype classes (no object dtype)."""
    from ..io.safe_pickle import allowed_globals

    out: list[Any] = [(obj, f"{m}.{n}") for (m, n), obj in allowed_globals(with_scipy=False).items()
                      if m.split(".")[0] == "numpy"]
    return out + [type(np.dtype(c)) for c in "?bBhHiIlLqQefdgFDGUS"]


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read an nnU-Net checkpoint with ``torch.load(weights_only=True)`` on the CPU.

    Raises :class:`ModelError` naming the file, and the refused global when the file names
    code (a crafted or foreign checkpoint); the file's code never runs."""
    import torch

    path = Path(path)
    try:
        with torch.serialization.safe_globals(_checkpoint_globals()):
            ck = torch.load(path, map_location=torch.device("cpu"), weights_only=True)
    except Exception as e:  # noqa: BLE001 - UnpicklingError, RuntimeError (bad zip), EOFError, ...
        refused = re.search(r"GLOBAL (\S+)", str(e))
        if refused:
            raise ModelError(f"{path}: refusing to load {refused.group(1)} from this checkpoint: an nnU-Net "
                             "checkpoint may hold only tensors, numbers and plain containers, and this one "
                             "names other code, which loading it would run (use the model's original files)"
                             ) from None
        raise ModelError(f"{path}: cannot read the nnU-Net checkpoint ({type(e).__name__}: "
                         f"{str(e).splitlines()[0] if str(e) else ''})") from None
    if not isinstance(ck, dict) or not {"network_weights", "trainer_name", "init_args"} <= set(ck):
        raise ModelError(f"{path}: not an nnU-Net v2 checkpoint (needs network_weights, trainer_name, init_args)")
    return ck


def _check_architecture(model: NnunetModel, configuration: str) -> None:
    """Refuse a plans.json whose network or building blocks are not classes of the trusted
    packages (nnU-Net imports every named object and calls the network with keyword
    arguments from the file). Importing those packages' modules is what nnU-Net does too."""
    import pydoc

    from nnunetv2.utilities.plans_handling.plans_handler import PlansManager  # type: ignore

    try:
        cm = PlansManager(model.plans).get_configuration(configuration)
        names = [("network", cm.network_arch_class_name, NETWORK_PACKAGES)]
        kwargs = cm.network_arch_init_kwargs
        names += [(k, kwargs[k], BLOCK_PACKAGES) for k in cm.network_arch_init_kwargs_req_import
                  if kwargs.get(k) is not None]
    except (KeyError, TypeError, AttributeError, ValueError) as e:
        raise ModelError(f"{model.folder}: plans.json has no usable configuration {configuration!r} ({e})") from e
    for what, name, packages in names:
        if not isinstance(name, str) or not name.startswith(packages):
            raise ModelError(f"{model.folder}: plans.json names {name!r} as the {what}, outside "
                             f"{' / '.join(p.rstrip('.') for p in packages)}: Intus runs only nnU-Net's own "
                             "network classes (a model folder that names other code is refused)")
        obj = pydoc.locate(name)
        if not isinstance(obj, type):
            raise ModelError(f"{model.folder}: plans.json names {name!r} as the {what}, which is not a class "
                             "of the installed packages")


_NNUNET_IO = threading.Lock()


@contextlib.contextmanager
def _nnunet_reads(checkpoints: dict[Path, dict[str, Any]]) -> Iterator[None]:
    """While nnU-Net initialises its predictor, its ``torch.load`` returns the checkpoints
    Intus already read with :func:`load_checkpoint` (by path) and reads any other file the
    same safe way; nnU-Net's own unrestricted unpickling never applies. The rest of ``torch``
    is unchanged for that module. An nnU-Net that loads checkpoints some other way is refused."""
    import torch
    from nnunetv2.inference import predict_from_raw_data as mod  # type: ignore

    if getattr(mod, "torch", None) is not torch:
        raise ModelError("the installed nnunetv2 loads checkpoints in a way Intus cannot check (it could run "
                         f"code from the model folder); {INSTALL_HINT}")
    loaded = {p.resolve(): ck for p, ck in checkpoints.items()}

    class SafeTorch:
        def __getattr__(self, name: str) -> Any:
            return getattr(torch, name)

        @staticmethod
        def load(f: Any, *args: Any, **kwargs: Any) -> Any:
            p = Path(f).resolve()
            return loaded[p] if p in loaded else load_checkpoint(p)

    with _NNUNET_IO:
        mod.torch = SafeTorch()
        try:
            yield
        finally:
            mod.torch = torch


def _missing_package(e: BaseException) -> str | None:
    """The top-level package a failed import lacked: an ``ImportError`` itself, or one that
    ``pydoc.locate`` (how nnU-Net finds network classes) wrapped in ``ErrorDuringImport``."""
    inner = getattr(e, "value", None) if type(e).__name__ == "ErrorDuringImport" else e
    if isinstance(inner, ImportError):
        name = inner.name or str(inner)
        return name.split(".")[0]
    return None


def _ras_reorient(image: Image):
    """(array in RAS voxel order [z,y,x], spacing zyx, inverse function) for NibabelIOWithReorient."""
    import nibabel as nib

    ras_affine = np.diag([-1.0, -1.0, 1.0, 1.0]) @ image.geometry.affine
    ijk = np.transpose(image.array, (2, 1, 0))
    ornt = nib.orientations.io_orientation(ras_affine)
    to_ras = nib.orientations.ornt_transform(ornt, nib.orientations.axcodes2ornt("RAS"))
    arr = nib.orientations.apply_orientation(ijk, to_ras)
    new_affine = ras_affine @ nib.orientations.inv_ornt_aff(to_ras, ijk.shape)
    zooms = np.linalg.norm(new_affine[:3, :3], axis=0)
    back = nib.orientations.ornt_transform(nib.orientations.axcodes2ornt("RAS"), ornt)

    def inverse(seg_zyx: NDArray) -> NDArray:
        return np.transpose(nib.orientations.apply_orientation(np.transpose(seg_zyx, (2, 1, 0)), back),
                            (2, 1, 0))

    return np.ascontiguousarray(np.transpose(arr, (2, 1, 0))), zooms[::-1], inverse


def predict_nnunet(image: Image, model_folder: str | Path, *, folds: list[str] | None = None,
                   checkpoint: str | None = None, device: str = "auto", tile_step_size: float = 0.5,
                   use_mirroring: bool = True, progress: Progress | None = None,
                   cancel: CancelToken | None = None) -> LabelMap:
    """Segment ``image`` with the nnU-Net v2 model in ``model_folder``; a label map on its grid.

    ``folds``: which folds to ensemble (default: all with a checkpoint); ``device``:
    ``"auto"`` (CUDA if available), ``"cuda"``, ``"cpu"`` or ``"mps"``. Raises
    :class:`ModelError` when ``nnunetv2`` is missing or the model fails to run,
    :class:`InputError` for a bad folder or an image the model cannot take.
    """
    progress = progress or no_progress()
    cancel = cancel or CancelToken()
    model = load_model_folder(model_folder, checkpoint)
    predictor_cls = _import_predictor()
    if len(model.channels) != 1:
        raise InputError(f"the model expects {len(model.channels)} input channels "
                         f"({', '.join(model.channels)}); Intus gives it one image", model.folder)
    use = folds or model.folds
    missing = sorted(set(use) - set(model.folds))
    if missing:
        raise InputError(f"fold(s) {', '.join(missing)} have no {model.checkpoint}", model.folder)
    cancel.raise_if_cancelled()
    import torch

    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    progress(0.05, "loading the nnU-Net model")
    paths = [model.folder / f"fold_{f}" / model.checkpoint for f in use]
    checkpoints = {p: load_checkpoint(p) for p in paths}  # before nnU-Net sees the folder
    init_args = checkpoints[paths[0]]["init_args"]
    configuration = init_args.get("configuration") if isinstance(init_args, dict) else None
    if not isinstance(configuration, str):
        raise ModelError(f"{model.folder}: the checkpoint names no configuration (init_args['configuration'])")
    try:
        _check_architecture(model, configuration)
        import inspect

        kw: dict[str, Any] = {"tile_step_size": tile_step_size, "use_gaussian": True,
                              "use_mirroring": use_mirroring, "device": torch.device(device),
                              "verbose": False, "verbose_preprocessing": False, "allow_tqdm": False}
        sig = inspect.signature(predictor_cls).parameters  # the flag was renamed in nnU-Net 2.3
        flag = "perform_everything_on_device" if "perform_everything_on_device" in sig else "perform_everything_on_gpu"
        kw[flag] = device == "cuda"
        predictor = predictor_cls(**kw)
        with _nnunet_reads(checkpoints):
            predictor.initialize_from_trained_model_folder(
                str(model.folder), use_folds=tuple(int(f) if f.isdigit() else f for f in use),
                checkpoint_name=model.checkpoint)
    except ModelError:
        raise
    except Exception as e:  # nnU-Net raises plain exceptions of many kinds
        missing = _missing_package(e)
        if missing:  # e.g. timm, for the transformer architectures (Primus, EVA)
            raise ModelError(f"{model.folder}: this model's network needs the Python package {missing!r}, "
                             "which is not installed (Intus installs nnU-Net without timm/torchvision; "
                             "install it with a constraint pinning the installed torch)") from e
        raise ModelError(f"{model.folder}: the nnU-Net model could not be loaded: {e}") from e
    cancel.raise_if_cancelled()
    if model.reader == "NibabelIOWithReorient":
        arr, spacing, inverse = _ras_reorient(image)
    else:
        arr, spacing, inverse = image.array, image.geometry.spacing[::-1], (lambda a: a)
    progress(0.2, "nnU-Net inference")
    try:
        seg = predictor.predict_single_npy_array(np.asarray(arr, dtype=np.float32)[None],
                                                 {"spacing": [float(s) for s in spacing]}, None, None, False)
    except Exception as e:
        raise ModelError(f"{model.folder}: nnU-Net inference failed: {e}") from e
    cancel.raise_if_cancelled()
    seg = inverse(np.asarray(seg))
    if seg.shape != image.shape:
        raise ModelError(f"{model.folder}: nnU-Net returned shape {seg.shape} for an image of {image.shape}")
    progress(1.0, "nnU-Net done")
    params = {"model_folder": str(model.folder), "folds": list(use), "checkpoint": model.checkpoint,
              "device": device, "tile_step_size": tile_step_size, "use_mirroring": use_mirroring}
    return LabelMap(seg.astype(np.uint8), image.geometry, model.table, name=f"{image.name} nnU-Net",
                    provenance=make_provenance(METHOD, params, input=image.name,
                                               model_name=str(model.dataset.get("name", model.folder.parent.name))))


def nnunet_job(image: Image, model_folder: str | Path, **kwargs: Any) -> Job[LabelMap]:
    """A :class:`~engine.jobs.Job` running :func:`predict_nnunet` (same keyword arguments)."""
    return Job(f"nnU-Net ({Path(model_folder).name})",
               lambda progress, cancel: predict_nnunet(image, model_folder, progress=progress,
                                                       cancel=cancel, **kwargs))
