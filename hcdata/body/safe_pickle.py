"""Load user-supplied pickles (SMPL/SMPL-X model files, THuman fits) without running their code.

A pickle can call any importable function while loading; these files come from the internet, so
``find_class`` maps only the few classes such files really hold and refuses everything else:

  numpy arrays / dtypes / scalars           -> numpy (the array reconstructors only)
  scipy.sparse csc/csr matrices (J_regressor) -> a placeholder, converted to a dense ndarray
  chumpy Ch / Select objects (old SMPL pkl) -> a placeholder, converted to its ndarray
  trimesh TrackedArray (THuman scale/transl) -> plain numpy ndarray
  copyreg._reconstructor / object           -> only to rebuild the placeholders above

The result is converted recursively: every placeholder becomes a numpy array.
"""
from __future__ import annotations

import builtins
import io
import pickle
from pathlib import Path
from typing import Any

import numpy as np


class UnsafePickleError(pickle.UnpicklingError):
    def __init__(self, path, what: str):
        self.path, self.what = path, what
        super().__init__(f"{path}: refusing to unpickle {what} (only numpy / scipy.sparse / chumpy / "
                         f"trimesh arrays are allowed in body files)")


class _Placeholder:
    """Base for stand-ins; they only store the pickled state (no code runs)."""

    def __setstate__(self, state):
        self.state = state

    def __init__(self, *args):  # chumpy's pickles call the class with no args
        self.args = args


class _Chumpy(_Placeholder):
    def to_array(self) -> np.ndarray:
        st = self.state if isinstance(getattr(self, "state", None), dict) else {}
        if "x" in st:  # chumpy.ch.Ch: the value itself
            return np.asarray(_convert(st["x"]))
        if "a" in st and "idxs" in st:  # chumpy.reordering.Select: a.ravel()[idxs]
            src = _convert(st["a"])
            out = np.asarray(src).ravel()[np.asarray(_convert(st["idxs"]), dtype=np.int64)]
            if "preferred_shape" in st:
                out = out.reshape(tuple(st["preferred_shape"]))
            return out
        raise pickle.UnpicklingError(f"unsupported chumpy object with state keys {sorted(st)}")


class _Sparse(_Placeholder):
    def to_array(self) -> np.ndarray:
        from scipy import sparse

        st = self.state
        shape = tuple(st.get("_shape") or st.get("shape"))
        fmt = self.fmt
        data, indices, indptr = (np.asarray(_convert(st[k])) for k in ("data", "indices", "indptr"))
        cls = sparse.csc_matrix if fmt == "csc" else sparse.csr_matrix
        return cls((data, indices, indptr), shape=shape).toarray()


class _Csc(_Sparse):
    fmt = "csc"


class _Csr(_Sparse):
    fmt = "csr"


def _np_reconstruct():
    try:
        from numpy._core.multiarray import _reconstruct, scalar
    except ImportError:  # numpy < 2
        from numpy.core.multiarray import _reconstruct, scalar
    return _reconstruct, scalar


def _frombuffer():
    try:
        from numpy._core.numeric import _frombuffer as fb
    except ImportError:
        from numpy.core.numeric import _frombuffer as fb
    return fb


_PLACEHOLDERS = (_Chumpy, _Csc, _Csr)


def _safe_reconstructor(cls, base, state):
    # copyreg._reconstructor(cls, object, None) is how protocol 0/1 rebuilds plain objects.
    if cls not in _PLACEHOLDERS or base is not object:
        raise pickle.UnpicklingError(f"copyreg._reconstructor called for {cls!r}")
    return object.__new__(cls)


class SafeUnpickler(pickle.Unpickler):
    def __init__(self, file, path="<pickle>"):
        super().__init__(file, encoding="latin1")  # Python 2 SMPL pickles
        self.path = path

    def find_class(self, module: str, name: str):
        rec, scalar = _np_reconstruct()
        if module in ("numpy.core.multiarray", "numpy._core.multiarray"):
            if name == "_reconstruct":
                return rec
            if name == "scalar":
                return scalar
        if module in ("numpy.core.numeric", "numpy._core.numeric") and name == "_frombuffer":
            return _frombuffer()
        if module == "numpy" and name in ("ndarray", "dtype"):
            return getattr(np, name)
        if module == "numpy" and name in ("float64", "float32", "int64", "int32", "uint32", "bool_"):
            return getattr(np, name)
        if module.startswith("scipy.sparse") and name in ("csc_matrix", "csr_matrix"):
            return _Csc if name == "csc_matrix" else _Csr
        if module == "chumpy" or module.startswith("chumpy."):
            return _Chumpy
        if module == "trimesh.caching" and name == "TrackedArray":
            return np.ndarray  # an ndarray subclass; its data rebuilds as a plain ndarray
        if module in ("copyreg", "copy_reg") and name == "_reconstructor":
            return _safe_reconstructor
        if module in ("builtins", "__builtin__") and name in ("object", "set", "frozenset", "complex",
                                                              "slice", "bytearray"):
            return getattr(builtins, name)
        if module == "_codecs" and name == "encode":  # how py2-protocol pickles store bytes
            import codecs
            return codecs.encode
        raise UnsafePickleError(self.path, f"{module}.{name}")


def _convert(obj: Any) -> Any:
    if isinstance(obj, (_Chumpy, _Sparse)):
        return obj.to_array()
    if type(obj) is not np.ndarray and isinstance(obj, np.ndarray):
        return np.asarray(obj)
    if isinstance(obj, dict):
        return {k: _convert(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_convert(v) for v in obj)
    return obj


def loads(data: bytes, path="<bytes>") -> Any:
    return _convert(SafeUnpickler(io.BytesIO(data), path).load())


def load(path: str | Path) -> Any:
    """Unpickle a file with only the allowed classes; placeholders come back as numpy arrays."""
    path = Path(path)
    with open(path, "rb") as f:
        return _convert(SafeUnpickler(f, path).load())


__all__ = ["SafeUnpickler", "UnsafePickleError", "load", "loads"]
