"""Delaunay tetrahedralisation of a 3D point set behind one interface (numpy only, no torch).

Used by :class:`adele.model.tetgrid.TetGrid` to rebuild the grid connectivity (paper §3.2). This module
imports only numpy/scipy so that a background worker *process* can import it cheaply.

Back ends
---------
``"scipy"`` (default, BSD)
    ``scipy.spatial.Delaunay`` (Qhull). scipy always adds option ``Qt`` (triangulated output) to its
    defaults ``Qbb Qc Qz Q12``. With ``Qt`` a degenerate input (4+ cospherical points, e.g. a regular
    lattice) is triangulated with possibly *flat* (zero-volume) tets; those are detected here and the
    input is repaired (see ``repair``). ``QJ`` (joggle) would avoid flat tets but triangulates
    randomly *moved* copies of the points, so the result is not exactly Delaunay for the real
    positions and a nearly flat tet can come out inverted; we therefore do not use ``QJ`` by default
    (it can still be requested with ``qhull_options``; orientation is fixed afterwards either way).
    Qhull drops the GIL, so a background *thread* keeps the training loop running.
``"tetgen"`` (optional, AGPL: never a hard dependency)
    TetGen through the ``tetgen`` PyPI package. Its high-level ``tetgen.TetGen`` class of 0.8.x
    refuses point-only input ("Failed to load input faces"), but the bundled low-level extension
    ``tetgen._tetgen.PyTetgen`` accepts an empty face array and, with ``plc=0, quality=0`` (no ``-p``,
    no ``-q``), computes the plain Delaunay tetrahedralisation of the points (verified with 0.8.4).
    For older versions (0.6.x) the high-level class with point-only input is tried instead. Usability
    is probed once per process in a *subprocess* (so an incompatible build that segfaults cannot take
    the trainer down) and cached; :func:`tetgen_status` reports the outcome and the reason. TetGen
    silently merges duplicate points and renumbers its output nodes; input is de-duplicated here
    first and any remaining renumbering is mapped back by position. The TetGen extension holds the
    GIL, so background rebuilds with it should use a worker process.
``"warp"`` (GPU; what ``"auto"`` picks for a CUDA training device, :func:`resolve_backend`)
    :mod:`adele.delaunay.warp`: exact-predicate Delaunay (symbolic perturbation; seed stars and
    gift-wrapping waves) in NVIDIA Warp on ``ADELE_WARP_DELAUNAY_DEVICE`` (default: ``cuda:0`` when Warp
    sees a GPU, else the -- serial, slow -- Warp CPU path). It triangulates the points snapped to a 2^50
    lattice over their bounding box (8.9e-16 x extent); tets that come out non-positive for the unsnapped
    positions (only possible for input co-spherical within that) are handed back as "left out" points,
    which the front end jitters like Qhull's flat tets. Exactly co-spherical input (lattices) gives no
    flat tets. On a failure (reported by the kernels or by the on-device
    certification) it falls back to scipy with a warning. ``ADELE_DELAUNAY_VALIDATE=1`` additionally runs
    :func:`adele.delaunay.check.check_triangulation` against scipy and logs the report.
    :func:`repair_triangulation` restores the Delaunay property after the points moved, reusing the
    previous tets (falls back to a full rebuild; ``Triangulation.repaired`` says which ran); passing the
    previous :class:`Triangulation` chains on the device (its ``warp_result``: tets and face adjacency
    reused, CUDA tensors accepted without a copy to the host). With nothing to repair (no near-duplicate,
    no flat or non-positive tet) ``triangulate`` returns the warp result of one run checked on the device,
    skipping the host-side cKDTree and orientation passes (seconds at 1M points); else the loop below runs.

Front end (:func:`triangulate`) guarantees, for every back end:
  * input validation with clear :class:`TriangulationError`: fewer than 5 points, NaN/inf, all points
    (nearly) coplanar / collinear, wrong shape;
  * near-duplicate points (closer than ``dup_tol`` x bounding-box diagonal) are jittered
    (``repair="jitter"``, default), dropped from the triangulation (``"drop"``, reported as unused)
    or rejected (``"raise"``) -- always with a log line on logger ``adele.tetgrid``;
  * int32 tets [M,4], all positively oriented, det[b-a, c-a, d-a] > 0 (docs/conventions.md), obtained by
    swapping two indices where needed;
  * flat tets (|det| < ``flat_tol`` x longest edge^3) are repaired by jittering their corners and
    re-running (up to ``max_attempts``, jitter x10 per repair); if some remain, the ones with det > 0
    are kept and exactly flat ones dropped, with a warning (random points never get there; regular
    lattices can);
  * vertices referenced by no tet are reported in ``Triangulation.unused`` (and logged);
  * no tet references a missing vertex; the wall time is logged.

Jitter moves points by a random offset of length ``jitter`` x bbox diagonal (default 1e-5, far above
float32 resolution of positions in the unit ball); moved positions are rounded to float32 when the
input was float32 so that the caller can store them exactly. ``Triangulation.points`` holds the
positions actually triangulated and ``Triangulation.jittered`` the moved indices.
"""

from __future__ import annotations

import json
import logging
import subprocess
import sys
import time
from dataclasses import dataclass, field

import numpy as np

from adele import envvars
from adele.numfmt import decimals

logger = logging.getLogger("adele.tetgrid")

__all__ = [
    "Triangulation",
    "TriangulationError",
    "triangulate",
    "available_backends",
    "tetgen_status",
    "tet_signed_volumes6",
    "orient_tets",
    "repair_triangulation",
    "BACKENDS",
]


class TriangulationError(ValueError):
    """Bad input for (or unrecoverable failure of) the Delaunay tetrahedralisation."""


@dataclass
class Triangulation:
    """Result of :func:`triangulate`.

    Attributes:
        tets: int32 [M,4] vertex indices into ``points``, every tet positively oriented
            (det[b-a, c-a, d-a] > 0, docs/conventions.md).
        points: float64 [N,3] positions that were triangulated (the input, except ``jittered`` rows).
        jittered: int64 [J] indices of points moved by the repair (J = 0 normally).
        unused: int64 [U] indices of points referenced by no tet (U = 0 normally).
        n_flipped: number of tets re-oriented by swapping two indices.
        n_flat_dropped: number of zero-volume tets dropped after the repair attempts ran out.
        backend: back end name.
        seconds: wall time of the whole :func:`triangulate` call (validation, repair, orientation).
        backend_seconds: wall time spent inside the back end (summed over attempts).
        attempts: number of back end runs (1 normally).
        stage_seconds: wall time per front-end stage ("check", "dedup", "backend", "orient", "finish").
        repaired: True only when :func:`repair_triangulation`'s incremental repair produced the result
            (False for every full triangulation, including the one it runs when the repair cannot be used).
        warp_result: the :class:`adele.delaunay.warp.WarpResult` behind the result (device tets
            ``tets_wp`` and their certified face adjacency ``nb``) when the Warp back end produced it in
            one run on the unchanged input (``triangulate(backend="warp")``'s fast path, or a repair), else
            None. Pass the Triangulation (or this) to the next :func:`repair_triangulation` to reuse it.
            Holds device memory while referenced; dropped when the Triangulation is pickled (worker
            processes).

    With :func:`repair_triangulation` ``download=False`` on a CUDA Warp device, ``tets`` is None (the tets
    stay on the device: ``wp.to_torch(warp_result.tets_wp)`` views them as an int32 [M,4] tensor) and
    ``points`` a device copy of the caller's CUDA tensor (its dtype; no host transfer).
    """

    tets: np.ndarray
    points: np.ndarray
    jittered: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    unused: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    n_flipped: int = 0
    n_flat_dropped: int = 0
    backend: str = "scipy"
    seconds: float = 0.0
    backend_seconds: float = 0.0
    attempts: int = 1
    stage_seconds: dict = field(default_factory=dict)
    repaired: bool = False
    warp_result: object = None

    def __getstate__(self):  # device arrays cannot cross a process boundary
        state = dict(self.__dict__)
        state["warp_result"] = None
        return state


# --------------------------------------------------------------------------------------------------
# geometry helpers


def tet_signed_volumes6(points: np.ndarray, tets: np.ndarray, chunk: int = 1 << 13) -> np.ndarray:
    """6 x signed volume, det[b-a, c-a, d-a], of tets int [M,4] over points [N,3] (float64 [M]).

    Evaluated in cache-sized chunks of ``chunk`` tets (3-4x faster than one pass at 1M+ tets)."""
    p = np.asarray(points, dtype=np.float64)
    t = np.asarray(tets)
    out = np.empty(len(t), dtype=np.float64)
    for s in range(0, len(t), chunk):
        q = p[t[s : s + chunk]]  # [m,4,3], one gather
        b, c, d = q[:, 1] - q[:, 0], q[:, 2] - q[:, 0], q[:, 3] - q[:, 0]
        out[s : s + chunk] = (
            b[:, 0] * (c[:, 1] * d[:, 2] - c[:, 2] * d[:, 1])
            - b[:, 1] * (c[:, 0] * d[:, 2] - c[:, 2] * d[:, 0])
            + b[:, 2] * (c[:, 0] * d[:, 1] - c[:, 1] * d[:, 0])
        )
    return out


def _max_edge_len(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    q = np.asarray(points, dtype=np.float64)[tets]  # [M,4,3]
    best = np.zeros(len(tets))
    for i, j in ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)):
        e = q[:, i] - q[:, j]
        np.maximum(best, np.einsum("ij,ij->i", e, e), out=best)
    return np.sqrt(best)


def _flat_mask(points: np.ndarray, tets: np.ndarray, det: np.ndarray, flat_tol: float, diag: float) -> np.ndarray:
    """|det| < flat_tol * (longest edge)^3, evaluating edge lengths only where it can hold."""
    cand = np.flatnonzero(np.abs(det) < flat_tol * diag ** 3)
    flat = np.zeros(len(det), bool)
    if len(cand):
        flat[cand] = np.abs(det[cand]) < flat_tol * _max_edge_len(points, tets[cand]) ** 3
    return flat


def orient_tets(points: np.ndarray, tets: np.ndarray) -> tuple[np.ndarray, int, np.ndarray]:
    """Swap indices 2 and 3 of negatively oriented tets (on a copy).

    Returns (tets int32 [M,4], number flipped, |det| float64 [M]).
    """
    t = np.array(tets, dtype=np.int32, copy=True)
    det = tet_signed_volumes6(points, t)
    neg = det < 0
    n = int(neg.sum())
    if n:
        t[neg, 2], t[neg, 3] = t[neg, 3].copy(), t[neg, 2].copy()
    return t, n, np.abs(det)


# --------------------------------------------------------------------------------------------------
# back ends: each takes float64 [n,3] unique, finite, non-degenerate points and returns
# (tets int64 [M,4] indexing those points, missing int64 [k] indices the back end left out)


def _run_scipy(points: np.ndarray, qhull_options: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    from scipy.spatial import Delaunay

    try:
        from scipy.spatial import QhullError
    except ImportError:  # older scipy
        from scipy.spatial.qhull import QhullError  # type: ignore
    try:
        d = Delaunay(points, qhull_options=qhull_options)
    except QhullError as e:
        raise TriangulationError(f"scipy/Qhull failed: {str(e).strip().splitlines()[0]}") from e
    tets = np.asarray(d.simplices)  # int32
    missing = np.asarray(d.coplanar[:, 0], dtype=np.int64) if len(d.coplanar) else np.zeros(0, np.int64)
    return tets, missing


_TETGEN_STATUS: dict | None = None

# Runs inside the probe subprocess and (as a function) inside this process. Kept as source so the
# probe exercises exactly the code path the back end uses.
_TETGEN_CODE = r'''
def _tetgen_delaunay(points, method):
    import numpy as np
    if method == "lowlevel":
        from tetgen import _tetgen
        t = _tetgen.PyTetgen()
        t.load_mesh(np.ascontiguousarray(points, dtype=np.float64), np.zeros((0, 3), dtype=np.int32))
        t.tetrahedralize(plc=0, quality=0, quiet=1)
        nodes = np.asarray(t.return_nodes(), dtype=np.float64)
        tets = np.asarray(t.return_tets())
    elif method == "highlevel":
        import tetgen
        tg = tetgen.TetGen(np.ascontiguousarray(points, dtype=np.float64))
        out = tg.tetrahedralize(plc=0, quality=0, quiet=1)
        nodes = np.asarray(out[0], dtype=np.float64)
        tets = np.asarray(out[1])
    else:
        raise ValueError(method)
    if tets.size and tets.min() == 1 and tets.max() == len(nodes):  # one-based output
        tets = tets - 1
    return nodes, tets
'''
exec(_TETGEN_CODE)  # defines _tetgen_delaunay

_TETGEN_PROBE = _TETGEN_CODE + r'''
import json, sys
import numpy as np
res = {"usable": False, "method": None, "version": None, "reason": ""}
try:
    import tetgen
    res["version"] = getattr(tetgen, "__version__", "unknown")
except Exception as e:
    res["reason"] = f"import tetgen failed: {type(e).__name__}: {e}"
    print(json.dumps(res)); sys.exit(0)
rng = np.random.default_rng(0)
pts = rng.uniform(-1.0, 1.0, (64, 3))
reasons = []
for method in ("lowlevel", "highlevel"):
    try:
        nodes, tets = _tetgen_delaunay(pts, method)
        if nodes.shape != pts.shape or np.abs(nodes - pts).max() > 0:
            raise RuntimeError(f"output nodes differ from input ({nodes.shape})")
        if tets.ndim != 2 or tets.shape[1] != 4 or tets.min() < 0 or tets.max() >= len(pts):
            raise RuntimeError(f"bad tet array {tets.shape}")
        a = pts[tets[:, 0]]
        det = np.einsum("ij,ij->i", np.cross(pts[tets[:, 1]] - a, pts[tets[:, 2]] - a), pts[tets[:, 3]] - a)
        from scipy.spatial import ConvexHull
        if abs(np.abs(det).sum() / 6.0 - ConvexHull(pts).volume) > 1e-9:
            raise RuntimeError("tets do not tile the convex hull")
        res.update(usable=True, method=method, reason=f"point-only Delaunay via {method} API works")
        break
    except Exception as e:
        reasons.append(f"{method}: {type(e).__name__}: {str(e).strip()[:200]}")
if not res["usable"]:
    res["reason"] = "; ".join(reasons)
print(json.dumps(res))
'''


def tetgen_status(refresh: bool = False) -> dict:
    """Whether the optional tetgen back end is usable here (probed once in a subprocess, cached).

    Returns a dict {"usable": bool, "method": "lowlevel"|"highlevel"|None, "version": str|None,
    "reason": str}. Set environment variable ``ADELE_TETGEN_PROBE=0`` to skip the subprocess and probe
    in-process (only the import is then checked; the first real call reveals any failure).
    """
    global _TETGEN_STATUS
    if _TETGEN_STATUS is not None and not refresh:
        return _TETGEN_STATUS
    try:
        import importlib.util

        if importlib.util.find_spec("tetgen") is None:
            _TETGEN_STATUS = {"usable": False, "method": None, "version": None,
                              "reason": "package 'tetgen' is not installed (optional extra: pip install tetgen)"}
            return _TETGEN_STATUS
    except Exception as e:  # pragma: no cover
        _TETGEN_STATUS = {"usable": False, "method": None, "version": None, "reason": f"find_spec failed: {e}"}
        return _TETGEN_STATUS
    if not envvars.get("ADELE_TETGEN_PROBE"):
        import tetgen  # noqa: F401

        _TETGEN_STATUS = {"usable": True, "method": "lowlevel", "version": getattr(tetgen, "__version__", None),
                          "reason": "subprocess probe disabled by ADELE_TETGEN_PROBE=0"}
        return _TETGEN_STATUS
    try:
        out = subprocess.run([sys.executable, "-c", _TETGEN_PROBE], capture_output=True, text=True, timeout=120)
        lines = [ln for ln in out.stdout.splitlines() if ln.startswith("{")]
        if out.returncode != 0 or not lines:
            st = {"usable": False, "method": None, "version": None,
                  "reason": f"tetgen probe subprocess exited with code {out.returncode}: {out.stderr.strip()[-300:]}"}
        else:
            st = json.loads(lines[-1])
    except Exception as e:
        st = {"usable": False, "method": None, "version": None, "reason": f"tetgen probe failed: {type(e).__name__}: {e}"}
    _TETGEN_STATUS = st
    logger.info("tetgen back end: usable=%s version=%s (%s)", st["usable"], st["version"], st["reason"])
    return st


def set_tetgen_status(status: dict | None) -> None:
    """Install a known :func:`tetgen_status` result (e.g. in a worker process, to skip the probe)."""
    global _TETGEN_STATUS
    _TETGEN_STATUS = dict(status) if status is not None else None


def _run_tetgen(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    st = tetgen_status()
    if not st["usable"]:
        raise TriangulationError(f"tetgen back end unusable: {st['reason']}")
    try:
        nodes, tets = _tetgen_delaunay(points, st["method"])  # noqa: F821 (defined by exec)
    except Exception as e:
        raise TriangulationError(f"tetgen failed: {type(e).__name__}: {str(e).strip()[:300]}") from e
    n = len(points)
    if nodes.shape == points.shape and np.array_equal(nodes, points):
        return tets, np.zeros(0, np.int64)
    # TetGen merged/renumbered nodes: map its nodes back to input indices by exact position.
    from scipy.spatial import cKDTree

    dist, idx = cKDTree(points).query(nodes, k=1)
    if np.any(dist > 0):
        raise TriangulationError(f"tetgen returned {int((dist > 0).sum())} nodes that are not input points")
    tets = idx[tets]
    used = np.zeros(n, bool)
    used[idx] = True
    return tets, np.flatnonzero(~used)


def _warp_device() -> str:
    from adele.delaunay import warp as dw

    return envvars.get("ADELE_WARP_DELAUNAY_DEVICE") or dw.warp_device_default()


def _warp_inverted(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Corners of tets that are not positive for the unsnapped positions (int64, unique)."""
    bad = tet_signed_volumes6(points, tets) <= 0
    return np.unique(tets[bad]).astype(np.int64) if bad.any() else np.zeros(0, np.int64)


def _warp_validate(points: np.ndarray, tets: np.ndarray) -> None:
    if not envvars.get("ADELE_DELAUNAY_VALIDATE"):
        return
    from adele.delaunay.check import check_triangulation

    rep = check_triangulation(points, tets, compare_scipy=True)
    (logger.info if rep.ok else logger.warning)("triangulate[warp] validation: %s", rep.summary())


def _warp_summary(res) -> str:
    """One log fragment for a :class:`~adele.delaunay.warp.WarpResult`: the seconds of its stages
    and the counts that explain them (waves, apex searches, cavity tets, the cavity refill's seconds, grid cells),
    e.g. ``"setup 0.021, check 0.048, cavity 1.02; waves 22, apex_searches 91234, grid 55x56x55"``."""
    st = ", ".join(f"{k} {v:.3f}" for k, v in res.stage_seconds.items())
    keys = ("waves", "apex_searches", "removed_tets", "new_tets", "verified_tets", "refill_s", "left_out_passes")
    cnt = [f"{k} {res.info[k]}" for k in keys if k in res.info]
    if "grid_dims" in res.info:
        cnt.append("grid " + "x".join(str(int(d)) for d in res.info["grid_dims"]))
    return "; ".join(x for x in (st, ", ".join(cnt)) if x)


def _triangulate_warp_fast(p: np.ndarray, diag: float, dup_tol: float, flat_tol: float, t_start: float,
                           stages: dict) -> Triangulation | None:
    """One warp run with the front end's checks done on the device: returns the result when there is
    nothing to repair (no near-duplicate, no snapped duplicate, no flat or non-positive tet for the
    input positions), else None (the generic loop then runs, with its jitter / drop / raise handling)."""
    try:
        from adele.delaunay import warp as dw
    except Exception:  # pragma: no cover
        return None
    t0 = time.perf_counter()
    try:
        dl = dw.WarpDelaunay(p, device=_warp_device())
        why = None
        if dl.n_dup:
            why = f"{dl.n_dup} duplicate points after snapping"
        elif dup_tol > 0 and dl.count_near_duplicates(dup_tol * diag):
            why = "near-duplicate points"
        stages["dedup"] = time.perf_counter() - t0
        if why is None:
            t1 = time.perf_counter()
            res = dw.triangulate_dl(dl, flat_tol=flat_tol, t_start=t1)
            backend_seconds = time.perf_counter() - t1
            if res.info["real_nonpositive"] or res.info["real_flat"]:
                why = (f"{res.info['real_nonpositive']} non-positive / {res.info['real_flat']} flat tets for the "
                       "input positions")
    except dw.WarpDelaunayError as e:
        why = str(e)
    if why is not None:
        logger.info("triangulate[warp]: %s; generic front-end path", why)
        return None
    tets = np.ascontiguousarray(res.tets, dtype=np.int32)
    _warp_validate(p, tets)
    stages.update(backend=backend_seconds, orient=0.0, finish=0.0)
    stages.update({f"warp_{k}": v for k, v in res.stage_seconds.items()})
    seconds = time.perf_counter() - t_start
    logger.info("triangulate[warp]: %d points -> %d tets in %.3f s (back end %.3f s on %s, checks on the device; %s)",
                len(p), len(tets), seconds, backend_seconds, res.device, _warp_summary(res))
    return Triangulation(tets=tets, points=p, backend="warp", seconds=seconds, backend_seconds=backend_seconds,
                         attempts=1, stage_seconds=stages, warp_result=res)


def _run_warp(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    try:
        from adele.delaunay import warp as dw
    except Exception as e:  # pragma: no cover (warp missing / broken)
        raise TriangulationError(f"warp back end unusable: {type(e).__name__}: {e}") from e
    dev = _warp_device()
    try:
        res = dw.triangulate_warp(points, device=dev)
    except dw.WarpDelaunayError as e:
        logger.warning("triangulate[warp]: %s; falling back to scipy for this run", e)
        return _run_scipy(points)
    logger.debug("triangulate[warp] on %s: %s", res.device, {k: decimals(v, 4) for k, v in res.stage_seconds.items()})
    inv = _warp_inverted(points, res.tets)
    if len(inv):
        logger.warning("triangulate[warp]: %d tets non-positive for the unsnapped positions (co-spherical within "
                       "the snapping resolution); their corners go back to the front end", len(inv))
    _warp_validate(points, res.tets)
    missing = np.union1d(res.missing, inv).astype(np.int64)
    return res.tets, missing


BACKENDS = ("scipy", "tetgen", "warp")


def resolve_backend(backend: str, device) -> str:
    """The concrete back end for ``backend`` on a training ``device`` (torch.device, str or
    :class:`adele.device.Device`): ``"auto"`` is the Warp Delaunay for a CUDA device and scipy otherwise
    (the Warp CPU path is serial, and scipy's Qhull beats it there); any other name is returned as given
    (validated). Both give the same tets for points in general position (Delaunay tets are unique)."""
    if backend == "auto":
        dev = getattr(device, "torch", device)
        return "warp" if str(dev).startswith("cuda") else "scipy"
    if backend not in BACKENDS:
        raise TriangulationError(f"unknown triangulation back end {backend!r}; choose from {BACKENDS} or 'auto'")
    return backend


def available_backends() -> list[str]:
    """Names of the back ends usable in this environment (scipy always; tetgen if its probe passes;
    warp when NVIDIA Warp is installed -- on a machine without CUDA it runs the slow serial CPU path)."""
    out = ["scipy"]
    if tetgen_status()["usable"]:
        out.append("tetgen")
    import importlib.util

    if importlib.util.find_spec("warp") is not None:
        out.append("warp")
    return out


# --------------------------------------------------------------------------------------------------
# front end


def _as_points(points) -> tuple[np.ndarray, bool]:
    if hasattr(points, "detach"):  # torch tensor, without importing torch
        points = points.detach().cpu().numpy()
    arr = np.asarray(points)
    was_f32 = arr.dtype == np.float32
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise TriangulationError(f"points must have shape [N,3], got {tuple(arr.shape)}")
    if not np.issubdtype(arr.dtype, np.floating) and not np.issubdtype(arr.dtype, np.integer):
        raise TriangulationError(f"points must be a real array, got dtype {arr.dtype}")
    return np.array(arr, dtype=np.float64, copy=True, order="C"), was_f32


def _check_points(p: np.ndarray, min_points: int = 5) -> float:
    n = len(p)
    if n < min_points:
        raise TriangulationError(f"need at least {min_points} points for a tetrahedralisation, got {n}")
    bad = ~np.isfinite(p).all(axis=1)
    if bad.any():
        idx = np.flatnonzero(bad)
        raise TriangulationError(
            f"{len(idx)} of {n} points have NaN/inf coordinates (first indices {idx[:8].tolist()})"
        )
    lo, hi = p.min(0), p.max(0)
    diag = float(np.linalg.norm(hi - lo))
    if diag == 0.0:
        raise TriangulationError(f"all {n} points are identical")
    c = (p - p.mean(0)) / diag
    _, vecs = np.linalg.eigh(c.T @ c / n)  # ascending eigenvalues; extents along the axes are accurate
    ext = np.ptp(c @ vecs, axis=0)  # relative extent along the thinnest .. widest principal axis
    if ext[0] < 1e-9:
        kind = "collinear" if ext[1] < 1e-9 else "coplanar"
        raise TriangulationError(
            f"all {n} points are (nearly) {kind} (relative thickness {ext[0]:.2e}); "
            "a 3D tetrahedralisation needs points spanning a volume"
        )
    return diag


def _near_duplicates(p: np.ndarray, tol: float) -> np.ndarray:
    """Indices (sorted, unique) of points within ``tol`` of a lower-indexed point."""
    from scipy.spatial import cKDTree

    pairs = cKDTree(p, balanced_tree=False, compact_nodes=False).query_pairs(tol, output_type="ndarray")
    if len(pairs) == 0:
        return np.zeros(0, np.int64)
    return np.unique(pairs.max(axis=1)).astype(np.int64)


def _jitter(p: np.ndarray, idx: np.ndarray, scale: float, rng: np.random.Generator, round_f32: bool) -> None:
    d = rng.normal(size=(len(idx), 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True) + 1e-300
    p[idx] += d * scale
    if round_f32:
        p[idx] = p[idx].astype(np.float32).astype(np.float64)


def triangulate(
    points,
    backend: str = "scipy",
    *,
    repair: str = "jitter",
    dup_tol: float = 1e-7,
    jitter: float = 1e-5,
    flat_tol: float = 1e-12,
    max_attempts: int = 3,
    seed: int = 0,
    qhull_options: str | None = None,
) -> Triangulation:
    """Delaunay tetrahedralisation with clean, positively oriented int32 output.

    Args:
        points: float [N,3] array (numpy or torch, any device; copied to float64 on the CPU), N >= 5.
        backend: "scipy" (default), "tetgen" (optional, see :func:`tetgen_status`), "warp" (GPU, see the
            module docstring) or "auto" (:func:`resolve_backend` for the device of ``points``: warp for a CUDA
            tensor, else scipy).
        repair: what to do with near-duplicate points, flat tets and points a back end left out:
            "jitter" (move them by ``jitter`` x bbox diagonal and re-run), "drop" (keep going without
            them; they are reported as unused) or "raise" (:class:`TriangulationError`).
        dup_tol: near-duplicate distance, relative to the bounding-box diagonal (0 disables the check).
        jitter: jitter length, relative to the bounding-box diagonal; x10 on each further repair.
        flat_tol: a tet is flat when |det| < flat_tol x (longest edge)^3 (a regular tet has 0.707).
            When the attempts run out, flat tets with det > 0 are kept (logged; dropping them would
            leave a crack) and exactly flat ones dropped (logged).
        max_attempts: maximum number of back end runs (repairs re-run the back end).
        seed: seed of the jitter generator (deterministic output).
        qhull_options: passed to scipy.spatial.Delaunay (None = scipy defaults "Qbb Qc Qz Q12" + "Qt").

    Returns:
        :class:`Triangulation`. Every event (jitter, drop, flip count, unused points, timing) is logged on
        logger ``adele.tetgrid``. Raises :class:`TriangulationError` on bad input or back end failure.
    """
    t_start = time.perf_counter()
    backend = resolve_backend(backend, getattr(points, "device", "cpu"))  # torch: its device; numpy: the CPU
    if repair not in ("jitter", "drop", "raise"):
        raise TriangulationError(f"repair must be 'jitter', 'drop' or 'raise', got {repair!r}")
    p, was_f32 = _as_points(points)
    n = len(p)
    diag = _check_points(p)
    stages = {"check": time.perf_counter() - t_start}
    if backend == "warp":
        tri = _triangulate_warp_fast(p, diag, dup_tol, flat_tol, t_start, stages)
        if tri is not None:
            return tri
    t_stage = time.perf_counter()
    rng = np.random.default_rng(seed)
    jittered: list[np.ndarray] = []
    excluded = np.zeros(n, bool)  # points left out of the triangulation ("drop")

    def handle(idx: np.ndarray, what: str, last: bool) -> bool:
        """Repair points idx; returns True when the back end must run again."""
        if repair == "raise":
            raise TriangulationError(f"{len(idx)} {what} (first indices {idx[:8].tolist()}); repair='raise'")
        if repair == "drop" or last:
            logger.warning("triangulate[%s]: dropping %d %s from the triangulation (first indices %s)",
                           backend, len(idx), what, idx[:8].tolist())
            excluded[idx] = True
            return False
        scale = jitter * diag * 10.0 ** len(jittered)  # escalate on repeated repairs
        logger.warning("triangulate[%s]: jittering %d %s by %.2e (first indices %s)",
                       backend, len(idx), what, scale, idx[:8].tolist())
        _jitter(p, idx, scale, rng, was_f32)
        jittered.append(idx)
        return True

    if dup_tol > 0:
        for attempt in range(max_attempts + 1):
            dup = _near_duplicates(p, dup_tol * diag)
            if len(dup) == 0 or not handle(dup, f"near-duplicate points (closer than {dup_tol * diag:.2e})",
                                           last=attempt == max_attempts):
                break

    stages["dedup"] = time.perf_counter() - t_stage
    orient_seconds = 0.0
    backend_seconds = 0.0
    attempts = 0
    n_flat_dropped = 0
    while True:
        attempts += 1
        last = attempts >= max_attempts
        sub = np.flatnonzero(~excluded)
        if len(sub) < 5:
            raise TriangulationError(f"only {len(sub)} points left after dropping degenerate ones")
        t0 = time.perf_counter()
        if backend == "scipy":
            tets, missing = _run_scipy(p[sub], qhull_options)
        elif backend == "warp":
            tets, missing = _run_warp(p[sub])
        else:
            tets, missing = _run_tetgen(p[sub])
        backend_seconds += time.perf_counter() - t0
        if len(sub) < n:  # map back to input indices (only when points were dropped)
            tets = sub[tets]
            missing = sub[missing]
        if len(tets) == 0:
            raise TriangulationError(f"back end {backend} produced no tetrahedra for {len(sub)} points")
        if len(missing) and handle(np.unique(missing), "points left out by the back end", last):
            continue
        t_stage = time.perf_counter()
        tets, n_flipped, det = orient_tets(p, tets)
        flat = _flat_mask(p, tets, det, flat_tol, diag)
        orient_seconds += time.perf_counter() - t_stage
        if flat.any():
            n_fl = int(flat.sum())
            if repair == "raise":
                raise TriangulationError(f"{n_fl} flat (near-zero-volume) tets; repair='raise'")
            if repair == "jitter" and not last:
                logger.warning("triangulate[%s]: %d flat tets (cospherical/coplanar input)", backend, n_fl)
                handle(np.unique(tets[flat]), "corners of flat tets", last=False)
                continue
            # attempts exhausted (or repair="drop"): a thin tet with det > 0 is kept (dropping it would
            # leave a non-conforming crack in the grid); exactly flat ones cannot be oriented: dropped.
            drop = det <= 0 if repair == "jitter" else flat
            n_flat_dropped = int(drop.sum())
            logger.warning("triangulate[%s]: %d flat tets remain after %d run(s): kept %d with det > 0, "
                           "dropped %d", backend, n_fl, attempts, n_fl - n_flat_dropped, n_flat_dropped)
            tets = tets[~drop]
        break

    t_stage = time.perf_counter()
    used = np.zeros(n, bool)
    used[tets.ravel()] = True
    unused = np.flatnonzero(~used).astype(np.int64)
    if len(unused):
        logger.warning("triangulate[%s]: %d of %d points are used by no tet (first indices %s)",
                       backend, len(unused), n, unused[:8].tolist())
    jit = np.unique(np.concatenate(jittered)).astype(np.int64) if jittered else np.zeros(0, np.int64)
    tets = np.ascontiguousarray(tets, dtype=np.int32)
    stages.update(backend=backend_seconds, orient=orient_seconds, finish=time.perf_counter() - t_stage)
    seconds = time.perf_counter() - t_start
    logger.info(
        "triangulate[%s]: %d points -> %d tets in %.3f s (back end %.3f s, %d run(s)); flipped %d, "
        "jittered %d, unused %d, flat dropped %d",
        backend, n, len(tets), seconds, backend_seconds, attempts, n_flipped, len(jit), len(unused), n_flat_dropped,
    )
    return Triangulation(
        tets=tets,
        points=p,
        jittered=jit,
        unused=unused,
        n_flipped=n_flipped,
        n_flat_dropped=n_flat_dropped,
        backend=backend,
        seconds=seconds,
        backend_seconds=backend_seconds,
        attempts=attempts,
        stage_seconds=stages,
    )


def _is_cuda_tensor(x) -> bool:
    return hasattr(x, "detach") and getattr(getattr(x, "device", None), "type", None) == "cuda"


def _check_points_tensor(t) -> None:
    """The input checks of :func:`_check_points` that a repair needs, on the tensor's device (one sync)."""
    if t.ndim != 2 or t.shape[1] != 3:
        raise TriangulationError(f"points must have shape [N,3], got {tuple(t.shape)}")
    if not t.is_floating_point():
        raise TriangulationError(f"points must be a real floating-point tensor, got dtype {t.dtype}")
    if t.shape[0] < 5:
        raise TriangulationError(f"need at least 5 points for a tetrahedralisation, got {t.shape[0]}")
    if not bool(t.isfinite().all()):
        raise TriangulationError(f"{int((~t.isfinite().all(1)).sum())} of {t.shape[0]} points have NaN/inf coordinates")


def _prev_for_repair(prev_tets, device: str):
    """What :func:`adele.delaunay.warp.repair` takes as previous tets: a WarpResult (adjacency
    reused) when one on ``device`` is at hand, else its device tets, else the array as given."""
    from adele.delaunay import warp as dw

    if isinstance(prev_tets, Triangulation):
        if prev_tets.warp_result is not None:
            prev_tets = prev_tets.warp_result
        elif prev_tets.tets is not None:
            prev_tets = prev_tets.tets
        else:
            raise TriangulationError("previous Triangulation has neither tets nor a warp_result")
    if isinstance(prev_tets, dw.WarpResult):
        same = str(dw.wp.get_device(prev_tets.device)) == str(dw.wp.get_device(device))
        return prev_tets if same else prev_tets.tets_wp  # an adjacency on another device is not reused
    if isinstance(prev_tets, dw.wp.array) or hasattr(prev_tets, "detach"):
        return prev_tets
    return np.asarray(prev_tets)


def repair_triangulation(points, prev_tets, backend: str = "warp", download: bool = True,
                         **kwargs) -> Triangulation:
    """Delaunay tets of the moved ``points`` float [N,3] from the previous triangulation ``prev_tets`` of the
    same point set (same row order), by local repair on the Warp device
    (:func:`adele.delaunay.warp.repair`: only the stars of vertices of failing tets / faces /
    hull edges are recomputed; certified on the device).

    Args:
        points: float [N,3]: numpy, or a torch tensor. A CUDA tensor goes to the Warp device without a
            copy to the host (validated there: shape, N >= 5, finite).
        prev_tets: int [M,4] numpy / torch (CUDA tensors are viewed on the device), a wp.vec4i array, a
            previous :class:`Triangulation` (its ``warp_result`` when set, else its ``tets``) or a
            :class:`~adele.delaunay.warp.WarpResult`; from a WarpResult on the same Warp device
            the certified face adjacency is reused (no sort) and the tets are read on the device.
        backend: must be "warp".
        download: copy the tets (and CUDA points) to the host. ``False`` on a CUDA Warp device returns
            ``tets=None`` (device tets in ``warp_result.tets_wp``) and ``points`` = a device copy of the input
            when it is a CUDA tensor; on the Warp CPU device the tets are always returned (a view, no copy).
        kwargs: passed to :func:`triangulate` when it runs (``flat_tol`` also to the repair).

    Returns a :class:`Triangulation` with the same guarantees as :func:`triangulate` (int32, all tets
    positive for the given positions), ``repaired=True`` and ``warp_result`` set (chain it into the next
    call). When the repair cannot be used -- it fell back, the snapped points have duplicates, a tet is
    non-positive for the unsnapped positions -- this runs :func:`triangulate` (``backend`` and ``kwargs``
    passed through) instead, logs why and returns its result (``repaired=False``, host tets).
    """
    t_start = time.perf_counter()
    if backend != "warp":
        raise TriangulationError(f"repair_triangulation supports backend 'warp' only, got {backend!r}")
    on_device = _is_cuda_tensor(points)
    if on_device:
        p_in = points.detach()
        _check_points_tensor(p_in)
        p = None
    else:
        p, _ = _as_points(points)
        _check_points(p)
        p_in = p
    why = None
    res = None
    try:
        from adele.delaunay import warp as dw

        dev = _warp_device()
        down = bool(download) or not str(dev).startswith("cuda")
        res = dw.repair(p_in, _prev_for_repair(prev_tets, dev), device=dev, full_fallback=False,
                        flat_tol=kwargs.get("flat_tol", 1e-12), download=down)
    except Exception as e:  # WarpDelaunayError (closure / certification), bad previous tets, warp missing
        why = f"{type(e).__name__}: {e}"
        res = None
    if res is not None and len(res.missing):
        why = f"{len(res.missing)} duplicate points after snapping"
    if res is not None and why is None and (res.info.get("real_nonpositive") or res.info.get("real_flat")):
        why = "flat or non-positive tets for the unsnapped positions"
    if why is not None:
        logger.warning("repair_triangulation[warp]: %s; full triangulation", why)
        return triangulate(points, backend, **kwargs)
    tets = None if res.tets is None else np.ascontiguousarray(res.tets, dtype=np.int32)
    if on_device and tets is not None:  # host result requested: the positions too (float64, as triangulate)
        p = p_in.double().cpu().numpy()
    if envvars.get("ADELE_DELAUNAY_VALIDATE"):
        _warp_validate(p if p is not None else p_in.double().cpu().numpy(),
                       tets if tets is not None else res.tets_wp.numpy().reshape(-1, 4))
    seconds = time.perf_counter() - t_start
    logger.info("repair_triangulation[warp]: %d points -> %d tets in %.3f s (%d stars recomputed in %d pass(es)%s; %s)",
                len(p_in), len(res.tets_wp), seconds, res.n_recomputed, res.passes,
                "" if tets is not None else ", tets left on " + str(res.device), _warp_summary(res))
    return Triangulation(tets=tets, points=p if p is not None else p_in.clone(), backend="warp", seconds=seconds,
                         backend_seconds=res.seconds, stage_seconds=dict(res.stage_seconds),
                         repaired=bool(res.repaired), warp_result=res)
