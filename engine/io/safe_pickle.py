"""The one restricted unpickler of Intus, for model files a user chooses (SMPL/STAR/SKEL pickles).

A pickle is a program: ``pickle.load`` calls whatever global the file names, so a crafted
model file runs code the moment it is opened. :func:`load_pickle` resolves globals only from
an explicit table (no prefix matching): numpy array / dtype / scalar reconstruction,
the scipy.sparse matrix and array classes (under their public and private module paths,
old and new scipy), the builtin containers pickles use, ``copyreg`` reconstruction of
those, and ``_codecs.encode`` restricted to latin-1 (bytes in protocol-2 pickles). Every
other global raises :class:`~intus.engine.errors.UnsupportedFormatError` naming the file
and the refused global, before anything from the file is called.

Modules named in ``stub_modules`` (``("chumpy",)`` for the published SMPL files) resolve to
inert :class:`InertNode` classes that only keep the pickled arguments and state: no code of
that package is imported or run. Python 2 pickles are read with ``encoding="latin1"``.
"""
from __future__ import annotations

import builtins
import copyreg
import pickle
from pathlib import Path
from typing import Any, BinaryIO, Iterable

from ..errors import InputError, UnsupportedFormatError

#: Python 2 module names used in old pickles -> their Python 3 names
_PY2_MODULES = {"__builtin__": "builtins", "copy_reg": "copyreg"}
#: builtins a model pickle needs (containers, complex; object as copyreg's base class)
_BUILTINS = ("dict", "list", "tuple", "set", "frozenset", "slice", "complex", "bytearray", "bytes", "object")
_SPARSE_FORMATS = ("bsr", "coo", "csc", "csr", "dia", "dok", "lil")


class InertNode:
    """Stands in for an object of a stubbed package: keeps the pickled state, runs nothing.

    ``_stub_of`` is the ``module.name`` the file named; constructor arguments are kept in
    ``_args``, a non-dict state in ``_state``, a dict state as attributes.
    """

    _stub_of = ""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.__dict__["_args"] = args

    def __setstate__(self, state: Any) -> None:
        if isinstance(state, dict):
            self.__dict__.update(state)
        else:
            self.__dict__["_state"] = state


_STUBS: dict[str, type] = {}


def _stub(module: str, name: str) -> type:
    key = f"{module}.{name}"
    if key not in _STUBS:
        _STUBS[key] = type(name, (InertNode,), {"_stub_of": key, "__module__": __name__})
    return _STUBS[key]


def _latin1_encode(obj: Any, encoding: str = "utf-8", errors: str = "strict") -> bytes:
    """``_codecs.encode`` as protocol-2 pickles use it for bytes: text codecs only."""
    if not isinstance(obj, str) or encoding.lower().replace("-", "").replace("_", "") != "latin1":
        raise pickle.UnpicklingError(f"_codecs.encode with {encoding!r} (only latin-1 bytes are allowed)")
    return obj.encode(encoding, errors)


def _reconstructor(cls: Any, base: Any, state: Any) -> Any:
    """``copyreg._reconstructor`` (protocol 0/1 objects); ``cls`` and ``base`` were allowed."""
    return copyreg._reconstructor(cls, base, state)  # type: ignore[attr-defined]


def _numpy_globals() -> dict[tuple[str, str], Any]:
    import numpy as np

    try:
        from numpy._core import multiarray, numeric  # numpy >= 2
    except ImportError:  # pragma: no cover - numpy 1.x
        from numpy.core import multiarray, numeric  # type: ignore[no-redef]
    out: dict[tuple[str, str], Any] = {("numpy", "ndarray"): np.ndarray, ("numpy", "dtype"): np.dtype}
    for pkg in ("numpy.core", "numpy._core"):  # pickles from numpy 1 / numpy 2
        out[(f"{pkg}.multiarray", "_reconstruct")] = multiarray._reconstruct
        out[(f"{pkg}.multiarray", "scalar")] = multiarray.scalar
        out[(f"{pkg}.numeric", "_frombuffer")] = numeric._frombuffer  # protocol 5
    return out


def _scipy_sparse_globals() -> dict[tuple[str, str], Any]:
    import scipy.sparse as sp

    out: dict[tuple[str, str], Any] = {}
    for fmt in _SPARSE_FORMATS:
        for kind in ("matrix", "array"):
            cls = getattr(sp, f"{fmt}_{kind}", None)
            if cls is None:  # pragma: no cover - scipy < 1.8 has no *_array
                continue
            for module in ("scipy.sparse", f"scipy.sparse._{fmt}", f"scipy.sparse.{fmt}"):
                out[(module, cls.__name__)] = cls
            if kind == "array":  # scipy 1.8 - 1.10 defined the arrays here
                out[("scipy.sparse._arrays", cls.__name__)] = cls
    return out


def _no_size(kind: type) -> Any:
    """``bytes`` / ``bytearray`` as pickles call them (from data), never ``kind(n)``: a few
    bytes of file asking for gigabytes of zeros."""
    def build(*args: Any) -> Any:
        if args and isinstance(args[0], int):
            raise pickle.UnpicklingError(f"{kind.__name__}(<size>) is not pickled data")
        return kind(*args)

    return build


def _base_globals() -> dict[tuple[str, str], Any]:
    out: dict[tuple[str, str], Any] = {("builtins", n): getattr(builtins, n) for n in _BUILTINS}
    out[("builtins", "bytes")] = _no_size(bytes)
    out[("builtins", "bytearray")] = _no_size(bytearray)
    out[("copyreg", "_reconstructor")] = _reconstructor
    out[("copyreg", "__newobj__")] = copyreg.__newobj__  # type: ignore[attr-defined]
    out[("_codecs", "encode")] = _latin1_encode
    return out


_ALLOWED: dict[tuple[str, str], Any] = {}
_SCIPY: dict[tuple[str, str], Any] = {}


def allowed_globals(with_scipy: bool = True) -> dict[tuple[str, str], Any]:
    """The allow-list ``{(module, name): object}``; the scipy.sparse entries (which import
    scipy) only with ``with_scipy``."""
    if not _ALLOWED:
        _ALLOWED.update(_base_globals())
        _ALLOWED.update(_numpy_globals())
    if with_scipy and not _SCIPY:
        _SCIPY.update(_scipy_sparse_globals())
    return {**_ALLOWED, **_SCIPY} if with_scipy else dict(_ALLOWED)


class RefusedGlobal(pickle.UnpicklingError):
    """A pickle named a global outside the allow-list."""

    def __init__(self, module: str, name: str) -> None:
        self.qualname = f"{module}.{name}"
        super().__init__(f"refusing to load {self.qualname}")


class SafeUnpickler(pickle.Unpickler):
    """``pickle.Unpickler`` resolving globals only from :func:`allowed_globals` (see the module)."""

    def __init__(self, file: BinaryIO, *, stub_modules: Iterable[str] = (), encoding: str = "latin1") -> None:
        super().__init__(file, encoding=encoding)
        self._stub_modules = tuple(stub_modules)

    def find_class(self, raw_module: str, name: str) -> Any:
        module = _PY2_MODULES.get(raw_module, raw_module)
        allowed_globals(with_scipy=False)
        obj = _ALLOWED.get((module, name))
        if obj is None and module.startswith("scipy.sparse"):  # import scipy only for files naming it
            allowed_globals()
            obj = _SCIPY.get((module, name))
        if obj is not None:
            return obj
        if any(module == m or module.startswith(m + ".") for m in self._stub_modules):
            return _stub(module, name)
        raise RefusedGlobal(raw_module, name)  # named as the file names it

    def persistent_load(self, pid: Any) -> Any:
        raise pickle.UnpicklingError("persistent references are not allowed in a model file")


def _refusal_message(qualname: str) -> str:
    return (f"refusing to load {qualname} from this file: a model pickle may hold only numpy and "
            "scipy.sparse arrays in plain containers, and this one names other code, which opening "
            "it would run (the file is corrupt or crafted; use the original model file)")


def load_pickle_file(fh: BinaryIO, path: str | Path, *, stub_modules: Iterable[str] = ()) -> Any:
    """:func:`load_pickle` on an open binary file ``fh`` (``path`` names it in errors)."""
    try:
        return SafeUnpickler(fh, stub_modules=stub_modules).load()
    except RefusedGlobal as exc:
        raise UnsupportedFormatError(_refusal_message(exc.qualname), path) from None
    except RecursionError:
        raise InputError("cannot read the pickle: nested too deeply", path) from None
    except MemoryError:
        raise InputError("cannot read the pickle: it needs more memory than is available", path) from None
    except Exception as exc:  # noqa: BLE001 - a damaged pickle fails in many ways (EOF, bad opcodes, ...)
        raise InputError(f"cannot read the pickle ({type(exc).__name__}: {exc})", path) from exc


def load_pickle(path: str | Path, *, stub_modules: Iterable[str] = ()) -> Any:
    """Read the pickle at ``path`` without running code from it (see the module docstring).

    ``stub_modules``: packages whose classes become inert :class:`InertNode` stand-ins
    (e.g. ``("chumpy",)``). Raises :class:`UnsupportedFormatError` naming the file and the
    refused global, :class:`InputError` for a missing, unreadable or damaged file.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError("model file not found", path)
    try:
        fh = open(path, "rb")
    except OSError as exc:
        raise InputError(f"cannot open the file ({exc.strerror or exc})", path) from exc
    with fh:
        return load_pickle_file(fh, path, stub_modules=stub_modules)
