"""Tensors and plain data in torch's file format, read back with ``torch.load(weights_only=True)``.

A full unpickling ``torch.load`` (``weights_only`` off) runs whatever a pickle asks for, so a crafted
file runs code on load. Everything adele writes with torch (checkpoints, the state rank 0 broadcasts
under torchrun) is therefore restricted to what torch's weights-only unpickler rebuilds: tensors, ``None``, ``bool``,
``int``, ``float``, ``str``, and ``dict`` / ``OrderedDict`` (a module state_dict keeps its
``_metadata``) / ``list`` / ``tuple`` of those. numpy arrays and scalars (the numpy RNG states, the
view sampler's permutation) are written as a tagged dict holding their bytes in a uint8 tensor
(:func:`encode`) and rebuilt exactly by :func:`decode`, so encoding then decoding is bit-identical. Any other
object is refused when writing (``TypeError`` naming where it sits in the state), not when reading.

Files of an older adele pickled numpy arrays directly. :data:`LEGACY_GLOBALS` names exactly the numpy
globals those files use; :func:`load` accepts them only with ``legacy_numpy=True`` (still through the
weights-only unpickler, which refuses every other global).
"""

from __future__ import annotations

import io
from collections import OrderedDict

import numpy as np
import torch

_TAG = "__adele_ndarray__"
_PLAIN = (type(None), bool, int, float, str)


def encode(obj, where: str = "state"):
    """A copy of ``obj`` with numpy arrays / scalars replaced by tagged dicts; raises ``TypeError``
    for anything the weights-only unpickler could not rebuild."""
    if isinstance(obj, torch.Tensor):
        return obj
    if isinstance(obj, _PLAIN):
        return obj
    if isinstance(obj, (np.ndarray, np.generic)):
        a = np.asarray(obj)
        if a.dtype.hasobject:
            raise TypeError(f"{where}: numpy array of Python objects cannot be stored")
        raw = np.frombuffer(np.ascontiguousarray(a).tobytes(), dtype=np.uint8).copy()
        return {_TAG: a.dtype.str, "shape": list(a.shape), "scalar": isinstance(obj, np.generic),
                "bytes": torch.from_numpy(raw)}
    if type(obj) is OrderedDict or type(obj) is dict:
        out = OrderedDict() if type(obj) is OrderedDict else {}
        for k, v in obj.items():
            if not isinstance(k, (str, int)):
                raise TypeError(f"{where}: key {k!r} of type {type(k).__name__} cannot be stored")
            out[k] = encode(v, f"{where}[{k!r}]")
        md = getattr(obj, "_metadata", None)
        if md is not None:
            out._metadata = encode(md, f"{where}._metadata")
        return out
    if type(obj) in (list, tuple):
        return type(obj)(encode(v, f"{where}[{i}]") for i, v in enumerate(obj))
    raise TypeError(f"{where}: {type(obj).__module__}.{type(obj).__qualname__} cannot be stored "
                    "(tensors and plain data only, see adele.train.tensorfile)")


def decode(obj):
    """Inverse of :func:`encode` (tagged dicts back to numpy arrays / scalars)."""
    if isinstance(obj, dict):
        if _TAG in obj and set(obj) == {_TAG, "shape", "scalar", "bytes"}:
            raw = obj["bytes"].detach().to("cpu").numpy().tobytes()
            a = np.frombuffer(raw, dtype=np.dtype(obj[_TAG])).reshape(obj["shape"]).copy()
            return a[()] if obj["scalar"] else a
        out = OrderedDict() if type(obj) is OrderedDict else {}
        for k, v in obj.items():
            out[k] = decode(v)
        md = getattr(obj, "_metadata", None)
        if md is not None:
            out._metadata = md
        return out
    if type(obj) in (list, tuple):
        return type(obj)(decode(v) for v in obj)
    return obj


def save(obj, f) -> None:
    """``torch.save(encode(obj), f)`` (``f``: a path or a binary file object)."""
    torch.save(encode(obj), f)


def to_bytes(obj) -> bytes:
    buf = io.BytesIO()
    save(obj, buf)
    return buf.getvalue()


def _legacy_globals() -> list:
    """(object, "module.name") pairs for the numpy globals of older adele files (numpy 1 and 2 names)."""
    core = getattr(np, "_core", None) or np.core
    rec = core.multiarray._reconstruct
    dtype_classes = sorted({type(np.dtype(c)) for c in "?bBhHiIlLqQefdg"}, key=lambda t: t.__name__)
    return ([(rec, "numpy._core.multiarray._reconstruct"), (rec, "numpy.core.multiarray._reconstruct"),
             (np.ndarray, "numpy.ndarray"), (np.dtype, "numpy.dtype")]
            + [(t, f"{t.__module__}.{t.__name__}") for t in dtype_classes])


#: the only globals an older adele file may contain ("module.name" as torch reports them)
LEGACY_GLOBALS = frozenset(name for _, name in _legacy_globals())


def unsafe_globals(f) -> list:
    """The pickled globals of a torch file that the weights-only unpickler would refuse (read
    statically, nothing is executed); raises on a file torch cannot open."""
    return list(torch.serialization.get_unsafe_globals_in_checkpoint(f))


def load(f, map_location="cpu", legacy_numpy: bool = False):
    """``decode(torch.load(f, weights_only=True))``; ``legacy_numpy`` also lets the unpickler rebuild
    numpy arrays pickled directly (:data:`LEGACY_GLOBALS`, nothing else)."""
    if legacy_numpy:
        with torch.serialization.safe_globals(_legacy_globals()):
            return decode(torch.load(f, map_location=map_location, weights_only=True))
    return decode(torch.load(f, map_location=map_location, weights_only=True))


def from_bytes(data: bytes, map_location="cpu"):
    return load(io.BytesIO(data), map_location=map_location)
