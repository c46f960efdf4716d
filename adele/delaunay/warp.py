"""Delaunay tetrahedralisation in NVIDIA Warp (CUDA, or serially on the CPU with the same code) with
exact predicates, and incremental repair after the points moved: the host side (:class:`WarpDelaunay`,
:func:`triangulate_warp`, :func:`triangulate_dl`, :func:`repair`).

Conventions: docs/conventions.md (tets [a, b, c, d] positively oriented, det[b-a, c-a, d-a] > 0).
No torch autograd here: a triangulation is not differentiable.

The parts, each with its part of the algorithm in its docstring:

* :mod:`.predicates`: exact orientation / insphere tests on points snapped to a 2^50 lattice (float64
  filter, 288-bit integer fallback) with symbolic perturbation;
* :mod:`.search`: the point grid and the exact searches (nearest neighbour, sphere pencil, apex of a face);
* :mod:`.star`: the star of each point (gift-wrapping around it), one thread per point;
* :mod:`.waves`: the default full build, gift-wrapping waves from seed stars;
* :mod:`.certify`: face adjacency and the on-device certification (the Delaunay lemma);
* :mod:`.repair`: repair after a move (cavity regrowth, star closure);
* :mod:`._common`: the Warp modules (:data:`WARP_MODULES`) and their options, the host helpers.

* **Output**: int32 tets positive for the snapped points; deterministic (sorted keys, scans, no
  float atomics). Every decision that shapes the result is exact, so CPU and CUDA give the same tets
  (``test_cpu_cuda_agree``; in a repair, float-only conditioning limits can change which tets are
  regrown, hence their order, not the set).

Limits: at most ``MAX_POINTS`` = 2^21 - 1 points (face keys pack 3 x 21 bits); a star whose link needs
more than ``LINK_CAP_BIG`` open edges fails the build (reported; :mod:`adele.delaunay` then falls
back to scipy). Exact duplicates after snapping are reported as ``missing`` (the front end jitters them).
Cold compile: ~5-15 s on the CPU (LLVM), ~20 s for sm_90 (NVRTC) when the kernels were one Warp module; they
are now spread over the modules of :data:`WARP_MODULES`, compiled side by side by the kernel preload; cached
afterwards.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from adele.ops._wp import wp

from ._common import WARP_MODULES, WarpDelaunayError, _compact_indices, _exclusive_scan, _sync, _total
from .certify import _k_check, _k_face_keys, _k_face_match, _k_near_dups, _k_real_orient, _k_unused_mark, _k_used
from .predicates import _k_pred
from .repair import _k_conflict, _k_range, _repair_cavity, _star_closure
from .search import (
    BLOCK, _Grid, _k_apex, _k_blocks, _k_cell_keys, _k_cell_load, _k_cell_start, _k_dup_keys, _k_dups, _k_quantize,
)
from .star import ST_ITER, ST_OVERFLOW, _k_compact, _k_count_bad, _k_set_prod, _k_star
from .waves import _full_waves
from ..numfmt import decimals

logger = logging.getLogger("adele.tetgrid")

__all__ = ["WarpDelaunay", "WarpResult", "WarpDelaunayError", "triangulate_warp", "triangulate_dl", "repair",
           "warp_device_default", "MAX_POINTS", "QBITS", "WARP_MODULES"]


QBITS = 50
MAX_POINTS = (1 << 21) - 1
LINK_CAP = 128  # open edges of a star's link (first pass)
LINK_CAP_BIG = 16384  # retry of the stars that overflowed
SCRATCH_EDGES = 1 << 25  # open-edge scratch entries per launch (batches the first pass)
CROWDED_SEEN = 3.0  # adaptive grid: crowded when a point sees more than this x (occupancy + 1) points per cell
CROWDED_CELLS_PER_POINT = 1.5  # ... and then this many cells per point (WarpDelaunay._fit_grid)


def _adaptive_default() -> bool:
    """``ADELE_DELAUNAY_ADAPTIVE`` = 1 / 0: the default of ``adaptive`` (:class:`WarpDelaunay`) for every
    caller, the tet grid's rebuilds included (unset: on); anything else is refused. A developer's A/B
    switch."""
    from adele import envvars

    return envvars.get("ADELE_DELAUNAY_ADAPTIVE")


def warp_device_default() -> str:
    """"cuda:0" when Warp sees a CUDA device, else "cpu"."""
    try:
        return "cuda:0" if wp.is_cuda_available() else "cpu"
    except Exception:  # pragma: no cover
        return "cpu"


@dataclass
class StarResult:
    tets: "wp.array"  # vec4i [M]
    prod: "wp.array | None"  # int32 [M] producing point (emit_all) or None
    n_bad: int
    status: np.ndarray | None  # status codes of the failing targets (only when n_bad)
    failed_points: np.ndarray | None


def _points_in(points, device: str):
    """float64 [N,3] Warp array on ``device`` from numpy or torch (a float64 CUDA tensor on that device is
    viewed without a copy), with the bounding box (numpy float64 [3] lo, extent). A ``wp.array`` of vec3d /
    [N,3] float64 on a CUDA device is viewed through torch (no copy of the points to the host)."""
    if isinstance(points, wp.array) and points.device.is_cuda:
        points = wp.to_torch(points)  # vec3d [N] -> float64 [N,3] view
    if hasattr(points, "detach"):  # torch tensor, without importing torch here
        t = points.detach()
        if t.ndim != 2 or t.shape[1] != 3:
            raise ValueError(f"points must have shape [N,3], got {tuple(t.shape)}")
        if t.device.type == "cuda" and device.startswith("cuda"):
            t = t.double().contiguous()
            lo = t.amin(0).cpu().numpy()
            ext = t.amax(0).cpu().numpy() - lo
            return wp.from_torch(t, dtype=wp.vec3d), lo, ext
        points = t.cpu().numpy()
    p = np.ascontiguousarray(np.asarray(points, dtype=np.float64))
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must have shape [N,3], got {p.shape}")
    lo = p.min(0) if len(p) else np.zeros(3)
    ext = (p.max(0) - lo) if len(p) else np.zeros(3)
    return wp.array(p, dtype=wp.vec3d, device=device), lo, ext


class WarpDelaunay:
    """Snapped points, their spatial grid and the star / check kernels on one device.

    Args:
        points: float [N,3] (numpy, or a torch tensor), finite, 5 <= N <= MAX_POINTS.
        device: Warp device ("cpu", "cuda", "cuda:N"); default :func:`warp_device_default`.
        occupancy: target mean points per grid cell (6 is fastest on the CPU path; a benchmark knob).
        adaptive: shrink the cells when the points crowd (:meth:`_fit_grid`: a trained grid's full build
            6.77 -> 2.27 s on an H200); the triangulation is the same either way. None: the environment's
            ``ADELE_DELAUNAY_ADAPTIVE`` (default on).
    """

    def __init__(self, points, device: str | None = None, occupancy: float = 6.0, adaptive: bool | None = None):
        t0 = time.perf_counter()
        self.device = dev = device or warp_device_default()
        self.P, lo, ext = _points_in(points, dev)
        n = len(self.P)
        if n > MAX_POINTS:
            raise ValueError(f"warp Delaunay supports at most {MAX_POINTS} points, got {n}")
        if n < 5:
            raise ValueError(f"need at least 5 points, got {n}")
        self.n = n
        emax = float(ext.max())
        if not np.isfinite(emax) or emax <= 0:
            raise ValueError("points must be finite and not all identical")
        qmax = float(2**QBITS - 1)
        self.lo = lo
        self.scale = qmax / emax
        self.Q = wp.empty(n, dtype=wp.vec3d, device=dev)
        wp.launch(_k_quantize, dim=n, inputs=[self.P, wp.vec3d(*lo), wp.float64(self.scale), wp.float64(qmax), self.Q],
                  device=dev)
        # grid: cubic cells of edge hc (snapped units) with ~occupancy points each
        qext = np.maximum(ext * self.scale, 1.0)
        g = self._fit_grid(qext, n, float(occupancy), _adaptive_default() if adaptive is None else bool(adaptive))
        dims = [g.gx, g.gy, g.gz]
        self.grid = g
        self.dims = tuple(dims)
        ncell = dims[0] * dims[1] * dims[2]
        self.ncell = ncell
        keys = wp.empty(2 * n, dtype=wp.int32, device=dev)
        vals = wp.empty(2 * n, dtype=wp.int32, device=dev)
        wp.launch(_k_cell_keys, dim=n, inputs=[self.Q, g, keys, vals], device=dev)
        wp.utils.radix_sort_pairs(keys, vals, n)
        cstart = wp.empty(ncell + 2, dtype=wp.int32, device=dev)
        wp.launch(_k_cell_start, dim=ncell + 2, inputs=[keys, n, cstart], device=dev)
        self.dup = wp.zeros(n, dtype=wp.int32, device=dev)
        ndup = wp.zeros(1, dtype=wp.int32, device=dev)
        wp.launch(_k_dups, dim=n, inputs=[self.Q, keys, vals, cstart, self.dup, ndup], device=dev)
        self.n_dup = int(ndup.numpy()[0])
        if self.n_dup:
            wp.launch(_k_dup_keys, dim=n, inputs=[self.dup, ncell, keys, vals], device=dev)
            wp.utils.radix_sort_pairs(keys, vals, n)
            wp.launch(_k_cell_start, dim=ncell + 2, inputs=[keys, n, cstart], device=dev)
        self.cstart = cstart
        self.cpts = vals
        nb = g.bx * g.by * g.bz
        self.blo = wp.empty(nb, dtype=wp.vec3d, device=dev)
        self.bhi = wp.empty(nb, dtype=wp.vec3d, device=dev)
        self.bcnt = wp.empty(nb, dtype=wp.int32, device=dev)
        wp.launch(_k_blocks, dim=nb, inputs=[self.Q, cstart, vals, g, self.blo, self.bhi, self.bcnt], device=dev)
        self.duplicates = np.flatnonzero(self.dup.numpy()).astype(np.int64) if self.n_dup else np.zeros(0, np.int64)
        self.seconds_setup = time.perf_counter() - t0

    @staticmethod
    def _grid_dims(qext: np.ndarray, hc: float) -> list:
        """Cells per axis for cubic cells of edge ``hc`` over the snapped extent ``qext``."""
        return [int(np.floor(e / hc)) + 1 for e in qext]

    @staticmethod
    def _grid(qext: np.ndarray, hc: float) -> _Grid:
        dims = WarpDelaunay._grid_dims(qext, hc)
        g = _Grid()
        g.gx, g.gy, g.gz = dims
        g.hc = hc
        g.bs = BLOCK
        g.bx, g.by, g.bz = [(d + BLOCK - 1) // BLOCK for d in dims]
        g.hb = hc * BLOCK
        return g

    def _fit_grid(self, qext: np.ndarray, n: int, occupancy: float, adaptive: bool) -> _Grid:
        """Cell size: ``occupancy`` points per cell on average over the bounding box, at most 8 n + 64
        cells. With ``adaptive``, one counting pass then measures the occupancy a point sees -- the
        point-weighted mean ``sum_c count_c^2 / n``, ``occupancy + 1`` for uniform points -- and when it
        is above :data:`CROWDED_SEEN` x that (the points crowd into a band around the surface, as a
        trained grid's do), the cells shrink to :data:`CROWDED_CELLS_PER_POINT` per point (a mean
        occupancy of 2/3 over the box). Every apex and nearest-neighbour search scans a point's
        neighbouring cells: crowded cells make each search test hundreds of points, cells much finer
        than that make the searches of the sparse points walk through empty cells.

        Measured on the 1M points of a trained DTU grid (``benchmarks/results/h200_delaunay_trained_grid.jsonl``,
        one H200, one call): at the box's 6 per cell a point sees 1,231 (4,376 of 169,400 cells hold
        every point) and a full build takes 6.91 s, a repair after an Adam step 1.57 s; 1 per cell
        (1.0M cells) 2.68 / 0.83 s, 1/2 (2.0M cells) 2.47 / 0.73 s, 1/4 2.93 / 0.74 s, 12 per cell
        5.30 / 2.05 s. Uniform points in a ball (252k) see 12 at 6 per cell, the fastest there (0.26 s;
        1 per cell 0.52 s), and keep the box's grid. ``grid_passes`` records (cell edge, cells, occupancy
        seen) per counting pass: one when the grid is kept, two when it shrank."""
        vol = float(np.prod(qext))
        cap = 8 * n + 64

        def ncell(hc):
            return int(np.prod(self._grid_dims(qext, hc)))

        def edge(occ):
            hc = (vol * occ / n) ** (1.0 / 3.0)
            hc = max(hc, float(qext.max()) / 512.0, 1.0)
            while ncell(hc) > cap:
                hc *= 1.25
            return hc

        g = self._grid(qext, edge(occupancy))
        self.grid_passes = []
        if not adaptive or self._seen(g) <= CROWDED_SEEN * (occupancy + 1.0):
            return g
        h2 = edge(1.0 / CROWDED_CELLS_PER_POINT)
        if h2 >= g.hc:  # the box's grid is already as fine
            return g
        g2 = self._grid(qext, h2)
        self._seen(g2)
        return g2

    def _seen(self, g: _Grid) -> float:
        """The occupancy a point sees on grid ``g`` (one counting kernel, one 8-byte read-back), appended
        to ``grid_passes``."""
        dev = self.device
        nc = g.gx * g.gy * g.gz
        counts = wp.zeros(nc, dtype=wp.int32, device=dev)
        sq = wp.zeros(1, dtype=wp.int64, device=dev)
        wp.launch(_k_cell_load, dim=self.n, inputs=[self.Q, g, counts, sq], device=dev)
        seen = 1.0 + 2.0 * float(sq.numpy()[0]) / self.n
        self.grid_passes.append((decimals(g.hc, 3), nc, decimals(seen, 2)))
        return seen

    # -- stars ---------------------------------------------------------------------------------
    def active_targets(self):
        """Indices of the non-duplicate points in grid-cell order (neighbouring threads work on nearby
        points: coherent memory access)."""
        return self.cpts[: self.n - self.n_dup]

    def _launch_star(self, rows, targets, emit_all, cap, slots, counts, status, direct, offs, out, ecap):
        dev = self.device
        n = len(rows)
        batch = max(1, SCRATCH_EDGES // ecap)
        edges = wp.empty(min(n, batch) * ecap, dtype=wp.vec2i, device=dev)
        for s0 in range(0, n, batch):
            r = rows[s0: min(n, s0 + batch)]
            wp.launch(_k_star, dim=len(r), inputs=[self.Q, self.cstart, self.cpts, self.blo, self.bhi, self.bcnt,
                                                   self.grid, r, targets, int(emit_all), cap, slots, counts, status,
                                                   direct, offs, out, edges, ecap], device=dev)

    def stars(self, targets, emit_all: bool, cap: int | None = None) -> StarResult:
        """Star tets of ``targets`` (int32 point indices): all of them (``emit_all``, with the producing
        point in ``prod``) or each tet once, from the owner vertex chosen by a hash of the tet."""
        dev = self.device
        nt = len(targets)
        if cap is None:
            cap = 48 if emit_all else 16
        if nt == 0:
            return StarResult(wp.empty(0, dtype=wp.vec4i, device=dev), wp.empty(0, dtype=wp.int32, device=dev) if emit_all
                              else None, 0, None, None)
        slots = wp.empty(nt * cap, dtype=wp.vec4i, device=dev)
        counts = wp.empty(nt, dtype=wp.int32, device=dev)
        status = wp.empty(nt, dtype=wp.int32, device=dev)
        dummy_i = wp.empty(1, dtype=wp.int32, device=dev)
        dummy_v = wp.empty(1, dtype=wp.vec4i, device=dev)
        rows = wp.array(np.arange(nt, dtype=np.int32), device=dev)
        self._launch_star(rows, targets, emit_all, cap, slots, counts, status, 0, dummy_i, dummy_v, LINK_CAP)
        nbad = wp.zeros(2, dtype=wp.int32, device=dev)
        wp.launch(_k_count_bad, dim=nt, inputs=[status, counts, cap, nbad], device=dev)
        n_bad, n_over = (int(x) for x in nbad.numpy())
        big_rows = np.zeros(0, np.int32)
        if n_bad:  # link overflow / iteration limit: retry those stars with a large open-edge list
            st = status.numpy()
            big_rows = np.flatnonzero((st & (ST_OVERFLOW | ST_ITER)) != 0).astype(np.int32)
            if len(big_rows):
                self._launch_star(wp.array(big_rows, device=dev), targets, emit_all, cap, slots, counts, status, 0,
                                  dummy_i, dummy_v, LINK_CAP_BIG)
            nbad.zero_()
            wp.launch(_k_count_bad, dim=nt, inputs=[status, counts, cap, nbad], device=dev)
            n_bad, n_over = (int(x) for x in nbad.numpy())
            if n_bad:
                st = status.numpy()
                bad = np.flatnonzero(st)
                tnp = targets.numpy()
                return StarResult(wp.empty(0, dtype=wp.vec4i, device=dev), None, n_bad, st[bad], tnp[bad])
        offs = _exclusive_scan(counts, dev)
        m = _total(counts, offs)
        out = wp.empty(max(m, 1), dtype=wp.vec4i, device=dev)
        wp.launch(_k_compact, dim=nt, inputs=[counts, offs, cap, slots, out], device=dev)
        if n_over:  # stars with more than cap tets to write: recompute them, writing straight to out
            cnp = counts.numpy()
            over = np.flatnonzero(cnp > cap).astype(np.int32)
            isbig = np.isin(over, big_rows)
            for sel, ecap in ((over[~isbig], LINK_CAP), (over[isbig], LINK_CAP_BIG)):
                if len(sel):
                    c2 = wp.empty(nt, dtype=wp.int32, device=dev)
                    s2 = wp.empty(nt, dtype=wp.int32, device=dev)
                    self._launch_star(wp.array(sel, device=dev), targets, emit_all, 0, dummy_v, c2, s2, 1, offs, out, ecap)
        out = out[:m]
        prod = None
        if emit_all:
            prod = wp.empty(max(m, 1), dtype=wp.int32, device=dev)
            wp.launch(_k_set_prod, dim=nt, inputs=[targets, counts, offs, prod], device=dev)
            prod = prod[:m]
        return StarResult(out, prod, 0, None, None)

    # -- adjacency and certification ------------------------------------------------------------
    def adjacency(self, tets):
        """(nb int32 [4M]: for face f of tet t, nb[4t+f] = 4t'+f' of the tet sharing it or -1 on the hull;
        number of faces shared by more than two tets or by two tets on the same side)."""
        dev = self.device
        m = len(tets)
        nf = 4 * m
        keys = wp.empty(2 * nf, dtype=wp.uint64, device=dev)
        vals = wp.empty(2 * nf, dtype=wp.int32, device=dev)
        wp.launch(_k_face_keys, dim=nf, inputs=[tets, keys, vals], device=dev)
        wp.utils.radix_sort_pairs(keys, vals, nf, 0, 42 + max(1, int(self.n - 1).bit_length()))  # key < 2^(42+k)
        nb = wp.empty(nf, dtype=wp.int32, device=dev)
        err = wp.zeros(1, dtype=wp.int32, device=dev)
        wp.launch(_k_face_match, dim=nf, inputs=[keys, vals, nf, tets, nb, err], device=dev)
        return nb, int(err.numpy()[0])

    def check(self, tets, nb=None):
        """Mark the vertices of non-positive tets, non-locally-Delaunay faces, reflex hull edges and
        unused points. Returns (mark int32 [N] wp.array, n_violations, n_face_errors, n_unused, nb); the
        failing tets (tbad int32 [M]) are left in ``self.last_tbad`` and the mark in ``self.last_mark`` (also
        after :meth:`certify`, which returns only the counts)."""
        dev = self.device
        face_err = 0
        if nb is None:
            nb, face_err = self.adjacency(tets)
        self.last_mark = mark = wp.zeros(self.n, dtype=wp.int32, device=dev)
        self.last_tbad = tbad = wp.zeros(max(len(tets), 1), dtype=wp.int32, device=dev)
        nviol = wp.zeros(1, dtype=wp.int32, device=dev)
        used = wp.zeros(self.n, dtype=wp.int32, device=dev)
        if len(tets):
            wp.launch(_k_check, dim=len(tets), inputs=[tets, nb, self.Q, mark, tbad, nviol], device=dev)
            wp.launch(_k_used, dim=len(tets), inputs=[tets, used], device=dev)
        nun = wp.zeros(1, dtype=wp.int32, device=dev)
        wp.launch(_k_unused_mark, dim=self.n, inputs=[used, self.dup, mark, nun], device=dev)
        return mark, int(nviol.numpy()[0]), face_err, int(nun.numpy()[0]), nb

    def certify(self, tets, nb=None) -> tuple[bool, dict]:
        """True when ``tets`` (wp.array vec4i) is the (symbolically perturbed) Delaunay tetrahedralisation
        of the snapped points: faces matched by two oppositely oriented tets or on the hull, every tet
        positive, every interior face locally Delaunay, every hull edge convex, every point used
        (Delaunay lemma). ``info`` holds the counts and ``nb`` (the face adjacency, reusable by :func:`repair`)."""
        _, nviol, face_err, nun, nb = self.check(tets, nb)
        info = {"violations": nviol, "face_errors": face_err, "unused": nun, "nb": nb}
        return (nviol == 0 and face_err == 0 and nun == 0 and len(tets) > 0), info

    def real_orientation(self, tets, flat_tol: float) -> tuple[int, int]:
        """(tets with det <= 0, flat tets with |det| < flat_tol * longest edge^3) for the *input* positions."""
        nbad = wp.zeros(2, dtype=wp.int32, device=self.device)
        if len(tets):
            wp.launch(_k_real_orient, dim=len(tets), inputs=[self.P, tets, wp.float64(flat_tol), nbad], device=self.device)
        a, b = nbad.numpy()
        return int(a), int(b)

    def count_near_duplicates(self, tol: float) -> int:
        """Points within ``tol`` (input units) of a lower-indexed point (exact snapped duplicates excluded:
        they are counted in ``n_dup``)."""
        n = wp.zeros(1, dtype=wp.int32, device=self.device)
        na = self.n - self.n_dup
        wp.launch(_k_near_dups, dim=na, inputs=[self.P, self.Q, self.cstart, self.cpts, self.grid, wp.float64(tol),
                                                wp.float64(tol * self.scale * (1.0 + 1e-9) + 2.0), n], device=self.device)
        return int(n.numpy()[0])

    def predicate(self, idx: np.ndarray, mode: int) -> np.ndarray:
        """Test hook (see ``_k_pred``): idx int [K, 4 or 5] point indices."""
        a = wp.array(np.ascontiguousarray(idx, dtype=np.int32), dtype=wp.int32, device=self.device)
        out = wp.empty(len(idx), dtype=wp.int32, device=self.device)
        wp.launch(_k_pred, dim=len(idx), inputs=[self.Q, a, mode, out], device=self.device)
        return out.numpy()

    def apex(self, faces: np.ndarray) -> np.ndarray:
        """Test hook: apex index (or -1) on the positive side of each face int [K,3]."""
        fa = wp.array(np.ascontiguousarray(faces, dtype=np.int32), dtype=wp.vec3i, device=self.device)
        out = wp.empty(len(faces), dtype=wp.int32, device=self.device)
        wp.launch(_k_apex, dim=len(faces), inputs=[self.Q, self.cstart, self.cpts, self.blo, self.bhi, self.bcnt,
                                                    self.grid, fa, out], device=self.device)
        return out.numpy()

    def snapped(self) -> np.ndarray:
        """Snapped integer coordinates float64 [N,3] (what the predicates see)."""
        return self.Q.numpy()


@dataclass
class WarpResult:
    """Result of :func:`triangulate_warp` / :func:`repair`.

    ``tets`` int32 [M,4] numpy (None with ``download=False``) and ``tets_wp`` the same on the device
    (wp.vec4i [M]; ``wp.to_torch(tets_wp)`` views it as an int32 [M,4] tensor), positively oriented for
    the snapped points (so for the input points wherever the tet is not co-spherical/flat within the
    snapping resolution); ``missing`` int64 [K] exact duplicates after snapping, left out; ``nb`` the
    face adjacency of ``tets_wp`` when it was certified (lets the next :func:`repair` skip a sort).
    """

    tets: np.ndarray | None
    tets_wp: "wp.array"
    missing: np.ndarray
    device: str
    seconds: float
    stage_seconds: dict = field(default_factory=dict)
    certified: bool | None = None
    repaired: bool = False
    n_recomputed: int = 0
    passes: int = 0
    fallback: str | None = None
    info: dict = field(default_factory=dict)
    nb: "wp.array | None" = None


def _tets_in(tets, device):
    if isinstance(tets, wp.array):
        if tets.dtype != wp.vec4i:
            raise ValueError("tets must be a wp.array of vec4i")
        return tets if str(tets.device) == str(wp.get_device(device)) else wp.clone(tets, device=device)
    if hasattr(tets, "detach"):
        t = tets.detach()
        if t.ndim != 2 or t.shape[1] != 4:
            raise ValueError(f"tets must have shape [M,4], got {tuple(t.shape)}")
        t = t.int().contiguous()
        if t.device.type == "cuda" and str(device).startswith("cuda"):
            return wp.from_torch(t, dtype=wp.vec4i)
        tets = t.cpu().numpy()
    t = np.ascontiguousarray(np.asarray(tets, dtype=np.int32))
    if t.ndim != 2 or t.shape[1] != 4:
        raise ValueError(f"tets must have shape [M,4], got {t.shape}")
    return wp.array(t, dtype=wp.vec4i, device=device)


def _finish(dl, tets_wp, stages, t_start, download, flat_tol=None, **kw) -> WarpResult:
    if flat_tol is not None:
        info = kw.setdefault("info", {})
        info["real_nonpositive"], info["real_flat"] = dl.real_orientation(tets_wp, flat_tol)
    out = None
    if download:
        t0 = time.perf_counter()
        out = tets_wp.numpy().reshape(-1, 4).astype(np.int32, copy=False)
        stages["download"] = time.perf_counter() - t0
    info = kw.pop("info", {})
    nb = info.pop("nb", None)
    info.setdefault("grid_dims", dl.dims)
    if dl.grid_passes:
        info.setdefault("grid_passes", list(dl.grid_passes))  # (cell edge, cells, occupancy seen) per pass
    return WarpResult(tets=out, tets_wp=tets_wp, missing=dl.duplicates, device=dl.device,
                      seconds=time.perf_counter() - t_start, stage_seconds=stages, info=info, nb=nb, **kw)


def _full(dl: WarpDelaunay, verify: bool, stages: dict, method: str = "stars"):
    t0 = time.perf_counter()
    info = {}
    tets = None
    if method in ("waves", "auto"):
        try:
            tets, info = _full_waves(dl)
        except WarpDelaunayError as e:
            if method == "waves":
                raise
            logger.warning("warp delaunay: wave growth failed (%s); computing every star", e)
            info = {"waves_failed": str(e)}
        _sync(dl.device)
        stages["waves"] = time.perf_counter() - t0
        t0 = time.perf_counter()
    if tets is None:
        targets = dl.active_targets()
        res = dl.stars(targets, emit_all=False)
        _sync(dl.device)
        stages["stars"] = time.perf_counter() - t0
        if res.n_bad:
            codes = np.bitwise_or.reduce(res.status)
            raise WarpDelaunayError(f"{res.n_bad} star(s) failed (status bits {int(codes)}: 1 nn, 2 pencil, 4 first "
                                    f"tet, 8 link overflow, 16 iterations; first points {res.failed_points[:8].tolist()})")
        tets = res.tets
    certified = None
    if verify:
        t0 = time.perf_counter()
        certified, vinfo = dl.certify(tets)
        stages["verify"] = time.perf_counter() - t0
        if not certified:
            vinfo.pop("nb", None)
            raise WarpDelaunayError(f"warp triangulation failed certification: {vinfo}")
        info.update(vinfo)
    return tets, certified, info


def triangulate_warp(points, device: str | None = None, verify: bool = True, occupancy: float = 6.0,
                     download: bool = True, method: str = "auto", adaptive: bool | None = None) -> WarpResult:
    """Delaunay tetrahedralisation of ``points`` float [N,3] (numpy or torch) on a Warp device.

    ``method``: "waves" grows the tets from the stars of one seed point per grid block by gift-wrapping
    waves (each tet found about once); "stars" computes the star of every point (each tet found four
    times, one kernel, no copies to the host); "auto" (default) runs waves, and stars if they fail.
    Returns a :class:`WarpResult`. ``verify`` certifies the result on the device
    (:meth:`WarpDelaunay.certify`). ``occupancy`` / ``adaptive``: the point grid (:class:`WarpDelaunay`).
    Raises :class:`WarpDelaunayError` on failure.
    """
    t_start = time.perf_counter()
    dl = WarpDelaunay(points, device=device, occupancy=occupancy, adaptive=adaptive)
    _sync(dl.device)
    return triangulate_dl(dl, verify=verify, download=download, method=method,
                          stages={"setup": time.perf_counter() - t_start}, t_start=t_start)


def triangulate_dl(dl: WarpDelaunay, verify: bool = True, download: bool = True, method: str = "auto",
                   flat_tol: float | None = None, stages: dict | None = None, t_start: float | None = None) -> WarpResult:
    """:func:`triangulate_warp` on an existing :class:`WarpDelaunay`. With ``flat_tol``, ``info`` also gets
    ``real_nonpositive`` / ``real_flat``: tets with det <= 0 / |det| < flat_tol * longest edge^3 for the
    input (unsnapped) positions."""
    if method not in ("auto", "stars", "waves"):
        raise ValueError(f"method must be 'auto', 'stars' or 'waves', got {method!r}")
    t_start = time.perf_counter() if t_start is None else t_start
    stages = {} if stages is None else stages
    tets, certified, info = _full(dl, verify, stages, method)
    if flat_tol is not None:
        info["real_nonpositive"], info["real_flat"] = dl.real_orientation(tets, flat_tol)
    return _finish(dl, tets, stages, t_start, download, certified=certified, info=info)


def repair(points, prev_tets, device: str | None = None, max_passes: int = 12, verify: bool = True,
           occupancy: float = 6.0, full_fallback: bool = True, download: bool = True,
           prev_nb=None, method: str = "auto", flat_tol: float | None = None, max_star_fraction: float = 0.1,
           max_left_out: int = 4096, adaptive: bool | None = None) -> WarpResult:
    """Restore the Delaunay property of ``prev_tets`` (a triangulation of the same points before they
    moved: int [M,4] numpy / torch, a wp.vec4i array, or a previous :class:`WarpResult`, whose ``nb``
    is then reused) for the moved ``points`` float [N,3], recomputing only the stars of the vertices of
    failing tets / faces / hull edges and of points the old tets left out, then of every vertex whose
    star disagrees with the kept tets, until they all agree.

    ``method``: "cavity" removes the failing tets, grows the cavity until every kept tet on it has an
    empty circumsphere (then every kept tet is Delaunay, by the walk argument of the Delaunay lemma)
    and refills it wave by wave from its open faces (one exact apex search per new tet); "stars"
    recomputes the stars as above; "auto" (default) tries the cavity first, then the stars.

    A point that moved out of its old star into a kept tet far from the cavity is left out by the
    refill (kept tets are only checked against their neighbours); up to ``max_left_out`` such points are
    inserted by a second cavity pass over their conflict regions (seeded by the tets containing them:
    a box test of every tet against every such point, then the exact insphere test), up to 3 times. With "auto" the star recomputation
    gives up for a full rebuild once it would recompute more than ``max_star_fraction`` of the stars (a full
    build is cheaper then: on an H100 recomputing 98% of 1M stars took 10 s, a full build 1-2.6 s).

    Falls back to a full rebuild (``result.fallback`` says why, logged) when the closure does not
    converge within ``max_passes``, the old tets are not a face-matched complex, or certification fails
    (``full_fallback=False`` raises :class:`WarpDelaunayError` instead). With ``flat_tol`` the result's
    ``info`` has ``real_nonpositive`` / ``real_flat`` as in :func:`triangulate_dl`. ``occupancy`` /
    ``adaptive``: the point grid (:class:`WarpDelaunay`).
    """
    if method not in ("auto", "cavity", "stars"):
        raise ValueError(f"method must be 'auto', 'cavity' or 'stars', got {method!r}")
    t_start = time.perf_counter()
    stages = {}
    dl = WarpDelaunay(points, device=device, occupancy=occupancy, adaptive=adaptive)
    dev = dl.device
    _sync(dev)
    stages["setup"] = time.perf_counter() - t_start

    def fallback(why: str) -> WarpResult:
        if not full_fallback:
            raise WarpDelaunayError(f"repair failed: {why}")
        logger.warning("warp delaunay repair: %s; full rebuild", why)
        t0 = time.perf_counter()
        tets, certified, info = _full(dl, verify, stages, "auto")
        stages["full"] = time.perf_counter() - t0
        return _finish(dl, tets, stages, t_start, download, flat_tol, certified=certified, repaired=False, fallback=why,
                       info=info)

    if isinstance(prev_tets, WarpResult):
        prev_nb = prev_tets.nb if prev_nb is None else prev_nb
        prev_tets = prev_tets.tets_wp
    t0 = time.perf_counter()
    try:
        old = _tets_in(prev_tets, dev)
    except ValueError as e:
        return fallback(f"previous tets unusable ({e})")
    m_old = len(old)
    if m_old == 0:
        return fallback("no previous tets")
    if dl.n_dup:
        return fallback(f"{dl.n_dup} duplicate points after snapping")
    rng = wp.zeros(2, dtype=wp.int32, device=dev)
    wp.launch(_k_range, dim=m_old, inputs=[old, dl.n, rng], device=dev)
    if int(rng.numpy()[0]):
        return fallback("previous tets index points out of range")
    if prev_nb is not None and len(prev_nb) == 4 * m_old:
        nb, face_err = prev_nb, 0
    else:
        nb, face_err = dl.adjacency(old)
    if face_err:
        return fallback(f"previous tets are not face-matched ({face_err} bad faces)")
    mark, nviol, _, nun, nb = dl.check(old, nb)
    tbad = dl.last_tbad
    _sync(dev)
    stages["check"] = time.perf_counter() - t0
    if nviol == 0 and nun == 0:
        return _finish(dl, old, stages, t_start, download, flat_tol, certified=True, repaired=True, info={"violations": 0, "nb": nb})
    why_cavity = "points unused by the previous tets" if nun else None
    if method in ("auto", "cavity") and nun == 0:
        t0 = time.perf_counter()
        res_t, cinfo = _repair_cavity(dl, old, nb, tbad)
        _sync(dev)
        stages["cavity"] = time.perf_counter() - t0
        if res_t is not None:
            info = {"violations_before": nviol, **cinfo}
            certified = None
            if verify:
                t0 = time.perf_counter()
                certified, vinfo = dl.certify(res_t)
                stages["verify"] = time.perf_counter() - t0
                info.update(vinfo)
            if certified or not verify:
                return _finish(dl, res_t, stages, t_start, download, flat_tol, certified=certified, repaired=True,
                               n_recomputed=0, passes=cinfo["waves"], info=info)
            t0 = time.perf_counter()
            passes = 0
            while (passes < 3 and vinfo["violations"] == 0 and vinfo["face_errors"] == 0
                   and 0 < vinfo["unused"] <= max_left_out):
                # points left out by the refill: a cavity over their conflict regions inserts them
                passes += 1
                # the certification's mark: with no violations, exactly the left-out points
                left = _compact_indices(dl.last_mark, dev)
                tb2 = wp.zeros(len(res_t), dtype=wp.int32, device=dev)
                wp.launch(_k_conflict, dim=len(res_t), inputs=[res_t, dl.Q, left, len(left), tb2], device=dev)
                res2, cinfo2 = _repair_cavity(dl, res_t, vinfo["nb"], tb2)
                if res2 is None:
                    break
                res_t = res2
                certified, vinfo = dl.certify(res_t)
                info.update({"left_out_passes": passes, "left_out_inserted_tets": cinfo2["new_tets"]})
                if certified:
                    stages["left_out"] = time.perf_counter() - t0
                    info.update(vinfo)
                    return _finish(dl, res_t, stages, t_start, download, flat_tol, certified=True, repaired=True,
                                   n_recomputed=0, passes=cinfo["waves"], info=info)
            stages["left_out"] = time.perf_counter() - t0
            why_cavity = f"cavity result failed certification ({ {k: v for k, v in vinfo.items() if k != 'nb'} })"
        else:
            why_cavity = cinfo
    if method == "cavity":
        return fallback(f"cavity repair failed: {why_cavity}")
    if why_cavity and method == "auto":
        logger.info("warp delaunay repair: cavity regrowth not used (%s); recomputing stars", why_cavity)
    t0 = time.perf_counter()
    res_t, sinfo = _star_closure(dl, old, mark, method, max_passes, max_star_fraction)
    if res_t is None:
        return fallback(sinfo)
    n_s, passes = sinfo["recomputed"], sinfo["passes"]
    _sync(dev)
    stages["repair"] = time.perf_counter() - t0
    certified = None
    info = {"recomputed": n_s, "passes": passes, "violations_before": nviol, "unused_before": nun,
            "new_tets": sinfo["new_tets"], "kept_tets": sinfo["kept_tets"]}
    if verify:
        t0 = time.perf_counter()
        certified, cinfo = dl.certify(res_t)
        stages["verify"] = time.perf_counter() - t0
        info.update(cinfo)
        if not certified:
            info.pop("nb", None)
            return fallback(f"repaired tets failed certification ({ {k: v for k, v in cinfo.items() if k != 'nb'} })")
    return _finish(dl, res_t, stages, t_start, download, flat_tol, certified=certified, repaired=True, n_recomputed=n_s,
                   passes=passes, info=info)
