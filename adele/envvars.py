"""The ``ADELE_*`` environment variables: one table (:data:`SWITCHES`) and one parser (:func:`get`).

They are developer tools -- A/B timings of an op's variants, debugging checks, test and cache set-up --
listed in docs/development.md; a run itself is configured by its config file, not by these. Each
:class:`Switch` has a name, the values it allows, a default and one line of doc. :func:`get` reads the
environment at every call (tests and benchmarks change it between calls); unset or empty means the
default, and a value outside the allowed ones raises ``ValueError`` naming the variable and the value.

This module imports nothing from adele (every layer may read a switch, the data loaders without Warp).
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from typing import Any

__all__ = ["Switch", "SWITCHES", "HASHGRID_KEYS", "get"]

#: kinds of value: ``flag`` (1/0, also true/false, yes/no, on/off), ``int`` (any integer), ``count`` (an
#: integer >= 1), ``choice`` (one of ``choices``), ``device`` (cpu, cuda or cuda:N), ``path`` (any text)
KINDS = ("flag", "int", "count", "choice", "device", "path")


@dataclass(frozen=True)
class Switch:
    """One environment variable: ``name``, ``kind`` (:data:`KINDS`), ``default`` (returned when unset; None:
    the reader's own default, e.g. a per-device table or a computed count), ``doc`` (one line), ``choices``
    (kind ``choice``) and ``reader`` (the module that acts on it)."""

    name: str
    kind: str
    default: Any
    doc: str
    reader: str
    choices: tuple = ()

    @property
    def allowed(self) -> str:
        """The allowed values, as the docs table and the error messages write them."""
        return {"flag": "0 or 1", "int": "an integer", "count": "an integer >= 1", "device": "cpu, cuda or cuda:N",
                "path": "a path"}.get(self.kind) or " | ".join(self.choices)


_TRUE, _FALSE = ("1", "true", "yes", "on"), ("0", "false", "no", "off")
_DEVICE = re.compile(r"cpu|cuda(:\d+)?")

#: the hash grid's kernel-variant keys (:data:`adele.ops.tuning.HASHGRID`) that ``ADELE_HASHGRID_<KEY>`` (both
#: device types) and ``ADELE_HASHGRID_CPU_<KEY>`` / ``ADELE_HASHGRID_CUDA_<KEY>`` (one) set, with their doc
HASHGRID_KEYS = {
    "LPT": "levels per thread (1..16)",
    "VEC": "vector row loads / reductions (0 falls back to element-wise code)",
    "PAIR": "F = 2 x-pair merging: bit 1 the gradient reductions, bit 2 the forward gathers",
    "MAXREG": "register cap of the forward / backward kernels (0: the compiler's choice)",
    "BLOCK": "threads per block (CUDA)",
    "REGATHER": "backward recomputes d features / dx instead of storing it (same bits, less memory)",
    "AGG": "warp-aggregated table-gradient scatter (CUDA)",
    "ROWPAIR": "forward stores two levels' features per 16-byte store (F = 2)",
}


def _switches():
    ops = "adele.ops"
    s = [
        Switch("ADELE_CPU_LAUNCH_THREADS", "count", 1,
               "threads one CPU hash-grid launch is split over, by level (opt-in; same bits for any count)",
               "adele.ops._launch"),
        Switch("ADELE_SH_BACKEND", "choice", "auto", "spherical-harmonics encoding: Warp kernel or torch ops "
               "(auto: Warp for float32)", "adele.ops.tuning", ("auto", "warp", "torch")),
        Switch("ADELE_SOFTPLUS_GRAD", "choice", "auto", "the SDF MLP's softplus derivative: Warp kernel or torch "
               "(auto: Warp on CUDA)", "adele.ops.tuning", ("auto", "warp", "torch")),
        Switch("ADELE_DEBUG", "flag", False, "marching tets checks the tet orientation on every call (a host sync)",
               "adele.ops.marching_tets"),
    ]
    for key, doc in HASHGRID_KEYS.items():
        s.append(Switch(f"ADELE_HASHGRID_{key}", "int", None, f"hash grid, both device types: {doc}", ops + ".tuning"))
        for dev in ("CPU", "CUDA"):
            s.append(Switch(f"ADELE_HASHGRID_{dev}_{key}", "int", None, f"hash grid, {dev} only: {doc}",
                            ops + ".tuning"))
    s += [
        Switch("ADELE_WARP_DELAUNAY_DEVICE", "device", None,
               "device of the Warp Delaunay (default: cuda:0 when Warp sees a GPU, else cpu)", "adele.delaunay.frontend"),
        Switch("ADELE_DELAUNAY_ADAPTIVE", "flag", True,
               "Warp Delaunay: finer grid cells when the points crowd (0: the bounding box's cells)", "adele.delaunay.warp"),
        Switch("ADELE_DELAUNAY_VALIDATE", "flag", False,
               "check every Warp triangulation against an independent float64 checker and scipy (slow)",
               "adele.delaunay.frontend"),
        Switch("ADELE_TETGEN_PROBE", "flag", True,
               "probe the optional tetgen back end in a subprocess (0: import it in-process)", "adele.delaunay.frontend"),
        Switch("ADELE_KERNEL_PRELOAD", "flag", True,
               "compile a run's Warp modules in the background while the scene loads", "adele.train.kernel_preload"),
        Switch("ADELE_DECODE_THREADS", "count", None,
               "threads decoding a split's images (default: min(8, cores); same result for any count)",
               "adele.data.scene"),
        Switch("ADELE_CACHE", "path", None, "cache of generated demo scenes (default: ~/.cache/adele)",
               "adele.data.synthetic"),
    ]
    return {x.name: x for x in s}


#: every ``ADELE_*`` variable adele reads, by name
SWITCHES: dict[str, Switch] = _switches()


def _parse(s: Switch, raw: str):
    v = raw.strip()
    if s.kind == "flag":
        if v.lower() in _TRUE:
            return True
        if v.lower() in _FALSE:
            return False
    elif s.kind in ("int", "count"):
        try:
            n = int(v)
        except ValueError:
            n = None
        if n is not None and (s.kind == "int" or n >= 1):
            return n
    elif s.kind == "choice":
        if v in s.choices:
            return v
    elif s.kind == "device":
        if _DEVICE.fullmatch(v):
            return v
    else:  # path
        return v
    raise ValueError(f"{s.name} must be {s.allowed}, got {raw!r}")


def get(name: str):
    """The value of switch ``name`` (a key of :data:`SWITCHES`) in the environment now: parsed per its kind,
    its default when unset or empty; ``ValueError`` for a value it does not allow."""
    s = SWITCHES[name]
    raw = os.environ.get(name, "")
    if raw.strip() == "":
        return s.default
    return _parse(s, raw)
