"""The restricted unpickler: crafted pickles are refused before any of their code runs (no
marker file appears), legitimate numpy / scipy.sparse pickles of every protocol load."""
import os
import pickle
import pickletools
import subprocess

import numpy as np
import pytest
import scipy.sparse as sp

from intus.engine.errors import InputError, UnsupportedFormatError
from intus.engine.io.safe_pickle import InertNode, allowed_globals, load_pickle

PROTOCOLS = (0, 2, 5)


class Reduce:
    """Pickles as ``func(*args)``: what a crafted file runs on a plain ``pickle.load``."""

    def __init__(self, func, *args):
        self.func, self.args = func, args

    def __reduce__(self):
        return self.func, self.args


def _exec_via_numpy(code):
    from numpy.testing._private.utils import runstring

    return Reduce(runstring, code, {})


def _scipy_import_helper(marker):
    # scipy's array-api shim imports any module and exec()s a star import of it
    from scipy._lib.array_api_compat._internal import clone_module

    return Reduce(clone_module, "os", {})


def payloads(marker):
    """(name, object whose unpickling writes ``marker`` or runs foreign code)."""
    touch = f"open({str(marker)!r}, 'w').close()"
    return [
        ("os.system", Reduce(os.system, f"touch '{marker}'")),
        ("builtins.exec", Reduce(exec, touch)),
        ("builtins.eval", Reduce(eval, touch)),
        ("numpy runstring", _exec_via_numpy(touch)),
        ("subprocess.Popen", Reduce(subprocess.Popen, ["touch", str(marker)])),
        ("scipy clone_module", _scipy_import_helper(marker)),
        ("nested in allowed containers", {"v_template": [np.zeros(2), (1, {"x": Reduce(os.system, f"touch '{marker}'")})]}),
        ("getattr trick", Reduce(getattr, np.ndarray, "tofile")),
        ("numpy.load", Reduce(np.load, str(marker), True)),
    ]


def _globals_of(data: bytes) -> set[str]:
    out, strings = set(), []
    for op, arg, _ in pickletools.genops(data):
        if op.name in ("GLOBAL", "INST"):
            out.add(arg.replace(" ", "."))
        elif isinstance(arg, str):
            strings.append(arg)
        if op.name == "STACK_GLOBAL":
            out.add(".".join(strings[-2:]))
    return out


def test_plain_pickle_would_run_the_payloads(tmp_path):
    """Control: the payloads are real (a plain pickle.load writes the marker)."""
    for name, obj in payloads(tmp_path / "m")[:2]:
        marker = tmp_path / "m"
        pickle.loads(pickle.dumps(obj, protocol=2))
        assert marker.exists(), name
        marker.unlink()


@pytest.mark.parametrize("protocol", PROTOCOLS)
def test_crafted_pickles_are_refused_and_run_nothing(tmp_path, protocol):
    marker = tmp_path / "marker"
    for name, obj in payloads(marker):
        path = tmp_path / f"evil_{protocol}.pkl"
        path.write_bytes(pickle.dumps(obj, protocol=protocol))
        with pytest.raises(UnsupportedFormatError, match="refusing to load") as err:
            load_pickle(path)
        msg = str(err.value)
        assert str(path) in msg, name
        refused = msg.split("refusing to load ", 1)[1].split(" ", 1)[0]
        assert refused in _globals_of(path.read_bytes()), name  # names what the file asked for
        assert refused not in {f"{m}.{n}" for m, n in allowed_globals()}, name
        assert not marker.exists(), f"{name} (protocol {protocol}) ran code"


def test_allowed_callables_cannot_be_bent(tmp_path):
    """Allowed names with hostile arguments: codecs other than latin-1, a refused class as
    the subtype of numpy's array reconstruction, persistent ids."""
    enc = tmp_path / "enc.pkl"
    enc.write_bytes(b"\x80\x02c_codecs\nencode\nX\x01\x00\x00\x00xX\x0a\x00\x00\x00zlib_codecq\x00\x86R.")
    with pytest.raises(InputError, match="latin-1"):
        load_pickle(enc)
    sub = tmp_path / "subtype.pkl"
    good = pickle.dumps(np.zeros(3), protocol=2)
    sub.write_bytes(good.replace(b"cnumpy\nndarray\n", b"cposix\nsystem\n"))
    assert sub.read_bytes() != good
    with pytest.raises(UnsupportedFormatError, match="posix.system"):
        load_pickle(sub)
    huge = tmp_path / "huge.pkl"  # 30 bytes asking for 64 GB of zeros
    huge.write_bytes(b"\x80\x02c__builtin__\nbytearray\n\x8a\x05\x00\x00\x00\x00\x10\x85R.")  # LONG1 2**36
    with pytest.raises(InputError, match="size"):
        load_pickle(huge)
    pid = tmp_path / "pid.pkl"
    pid.write_bytes(b"\x80\x02X\x01\x00\x00\x00aQ.")
    with pytest.raises(InputError, match="persistent"):
        load_pickle(pid)


def test_no_prefix_matching(tmp_path):
    """Names beside allowed ones (same module, same package) are refused."""
    for module, name in (("numpy", "load"), ("numpy.core.multiarray", "_reconstructx"),
                         ("scipy.sparse", "load_npz"), ("scipy.sparse._csc", "np"), ("builtins", "getattr"),
                         ("copyreg", "_extension_registry"), ("numpy.testing._private.utils", "runstring")):
        path = tmp_path / "g.pkl"
        path.write_bytes(b"\x80\x02c" + f"{module}\n{name}\n".encode() + b")R.")
        with pytest.raises(UnsupportedFormatError, match=f"refusing to load {module}.{name}"):
            load_pickle(path)


def _legit():
    rng = np.random.default_rng(3)
    dense = (rng.random((6, 5)) > 0.6) * rng.random((6, 5))
    sparse = {f"{fmt}_{kind}": getattr(sp, f"{fmt}_{kind}")(dense)
              for fmt in ("bsr", "coo", "csc", "csr", "dia", "dok", "lil") for kind in ("matrix", "array")}
    return {
        "f64": rng.random((4, 3)), "f32_fortran": np.asfortranarray(rng.random((3, 2)).astype(np.float32)),
        "u32": np.arange(6, dtype=np.uint32).reshape(2, 3), "bool": np.array([True, False]),
        "structured": np.array([(1, 2.0)], dtype=[("a", "<i4"), ("b", "<f8")]),
        "objects": np.array([1, "a", None], dtype=object), "scalar": np.float64(2.5), "i": np.int64(-7),
        "sparse": sparse, "containers": [(1, 2), {3, 4}, frozenset({5}), slice(1, 9, 2), 1 + 2j, b"\x00\xff", bytearray(b"ab"), b""],
        "names": ["pelvis", "femur_r"], "empty": np.zeros((0, 3)),
    }


def _assert_same(a, b):
    if sp.issparse(a):  # before dict: dok is a dict subclass
        assert type(a) is type(b) and a.shape == b.shape
        np.testing.assert_array_equal(a.toarray(), b.toarray())
    elif isinstance(a, dict):
        assert a.keys() == b.keys()
        for k in a:
            _assert_same(a[k], b[k])
    elif isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and a.shape == b.shape and a.flags.f_contiguous == b.flags.f_contiguous
        assert list(a.ravel()) == list(b.ravel()) if a.dtype == object else np.array_equal(a, b)
    elif isinstance(a, (list, tuple)):
        assert type(a) is type(b) and len(a) == len(b)
        for x, y in zip(a, b):
            _assert_same(x, y)
    else:
        assert type(a) is type(b) and a == b


@pytest.mark.parametrize("protocol", (0, 1, 2, 3, 4, 5))
def test_model_data_of_every_protocol_loads(tmp_path, protocol):
    data = _legit()
    path = tmp_path / "ok.pkl"
    path.write_bytes(pickle.dumps(data, protocol=protocol))
    _assert_same(data, load_pickle(path))


def test_python2_strings_and_stubbed_packages(tmp_path):
    """A Python-2 byte string (SHORT_BINSTRING) decodes as latin-1; classes of a stubbed
    package become inert nodes holding their state, never importing the package."""
    py2 = tmp_path / "py2.pkl"
    py2.write_bytes(b"\x80\x02}q\x00U\x04nameq\x01U\x04caf\xe9q\x02s.")
    assert load_pickle(py2) == {"name": "caf\u00e9"}
    stub = tmp_path / "stub.pkl"
    # chumpy.ch.Ch built with NEWOBJ and a dict state, as the published SMPL files do
    stub.write_bytes(b"\x80\x02cchumpy.ch\nCh\nq\x00)\x81q\x01}q\x02U\x01xK\x05sb.")
    with pytest.raises(UnsupportedFormatError, match="chumpy.ch.Ch"):
        load_pickle(stub)
    node = load_pickle(stub, stub_modules=("chumpy",))
    assert isinstance(node, InertNode) and node._stub_of == "chumpy.ch.Ch" and node.x == 5
    assert "chumpy" not in __import__("sys").modules


def test_damaged_and_missing_files_are_input_errors(tmp_path):
    good = pickle.dumps(_legit(), protocol=4)
    for i, blob in enumerate((b"", b"not a pickle", good[: len(good) // 2], b"\x80\x05\xff")):
        path = tmp_path / f"bad{i}.pkl"
        path.write_bytes(blob)
        with pytest.raises(InputError) as err:
            load_pickle(path)
        assert str(path) in str(err.value)
    with pytest.raises(InputError, match="not found"):
        load_pickle(tmp_path / "absent.pkl")
