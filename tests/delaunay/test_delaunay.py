"""Tests of adele.delaunay: clean, positively oriented Delaunay output for every back end and
clear errors / logged repairs on bad input (conventions: docs/conventions.md)."""

import logging

import numpy as np
import pytest
import torch
from scipy.spatial import ConvexHull, cKDTree

from adele.delaunay import frontend as dl
from adele.delaunay import TriangulationError, tet_signed_volumes6, triangulate

TETGEN = dl.tetgen_status()
BACKENDS = ["scipy"] + (["tetgen"] if TETGEN["usable"] else [])
needs_tetgen = pytest.mark.skipif(not TETGEN["usable"], reason=f"tetgen back end unusable: {TETGEN['reason']}")


def ball_points(n, seed=0, dtype=np.float32):
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return (d * 0.6 * rng.random(n)[:, None] ** (1 / 3)).astype(dtype)


def circumspheres(p, t):
    a = p[t[:, 0]]
    m = np.stack([p[t[:, k]] - a for k in (1, 2, 3)], 1)  # [M,3,3]
    rhs = 0.5 * (m ** 2).sum(-1)
    c = np.linalg.solve(m, rhs[..., None])[..., 0]
    return a + c, np.linalg.norm(c, axis=1)


def check_clean(tri, n):
    t = tri.tets
    assert t.dtype == np.int32 and t.ndim == 2 and t.shape[1] == 4
    assert t.min() >= 0 and t.max() < n
    det = tet_signed_volumes6(tri.points, t)
    assert (det > 0).all(), f"{(det <= 0).sum()} non-positive tets"
    # no tet listed twice, no repeated vertex within a tet
    assert len(np.unique(np.sort(t, 1), axis=0)) == len(t)
    assert (np.diff(np.sort(t, 1), axis=1) > 0).all()
    return det


@pytest.mark.parametrize("backend", BACKENDS)
def test_positive_delaunay_volume_all_used(backend):
    p = ball_points(3000, seed=1)
    tri = triangulate(p, backend)
    det = check_clean(tri, len(p))
    assert tri.backend == backend and tri.attempts == 1 and len(tri.jittered) == 0
    np.testing.assert_array_equal(tri.points, p.astype(np.float64))
    # every point used
    assert len(tri.unused) == 0 and len(np.unique(tri.tets)) == len(p)
    # volumes tile the convex hull
    hull = ConvexHull(tri.points).volume
    assert abs(det.sum() / 6.0 - hull) < 1e-9 * hull * 1e3
    # empty circumsphere on a random sample of tets
    rng = np.random.default_rng(0)
    sample = rng.choice(len(tri.tets), 400, replace=False)
    c, r = circumspheres(tri.points, tri.tets[sample].astype(np.int64))
    tree = cKDTree(tri.points)
    for ci, ri, tt in zip(c, r, tri.tets[sample]):
        inside = set(tree.query_ball_point(ci, ri * (1 - 1e-9)))
        assert inside <= set(tt.tolist()), f"points {inside - set(tt.tolist())} inside a circumsphere"


@needs_tetgen
def test_backends_agree():
    p = ball_points(4000, seed=2)
    a = triangulate(p, "scipy")
    b = triangulate(p, "tetgen")
    assert len(a.tets) == len(b.tets)
    # general position: the Delaunay tetrahedralisation is unique -> identical tet sets
    sa = np.unique(np.sort(a.tets, 1), axis=0)
    sb = np.unique(np.sort(b.tets, 1), axis=0)
    np.testing.assert_array_equal(sa, sb)


def test_tetgen_status_reports():
    st = dl.tetgen_status()
    assert set(st) >= {"usable", "method", "version", "reason"} and isinstance(st["reason"], str) and st["reason"]
    assert ("tetgen" in dl.available_backends()) == st["usable"]


def test_auto_backend_and_torch_input():
    p = torch.from_numpy(ball_points(500, seed=3))
    tri = triangulate(p, "auto")
    assert tri.backend == ("tetgen" if TETGEN["usable"] else "scipy")
    check_clean(tri, 500)


def test_orient_tets_swaps():
    p = ball_points(200, seed=4).astype(np.float64)
    tri = triangulate(p)
    t = tri.tets.copy()
    rng = np.random.default_rng(0)
    flip = rng.random(len(t)) < 0.5
    t[flip] = t[flip][:, [1, 0, 2, 3]]
    fixed, n, det = dl.orient_tets(p, t)
    assert n == flip.sum() and (tet_signed_volumes6(p, fixed) > 0).all()
    np.testing.assert_array_equal(np.sort(fixed, 1), np.sort(tri.tets, 1))


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda p: p[:4], "at least 5 points"),
        (lambda p: np.where(np.arange(len(p))[:, None] == 7, np.nan, p), "NaN/inf"),
        (lambda p: np.where(np.arange(len(p))[:, None] == 3, np.inf, p), "NaN/inf"),
        (lambda p: np.c_[p[:, :2], np.full(len(p), 0.25)], "coplanar"),
        (lambda p: np.outer(p[:, 0], [1.0, 2.0, 3.0]), "collinear"),
        (lambda p: np.ones_like(p), "identical"),
        (lambda p: p[:, :2], r"shape \[N,3\]"),
    ],
)
@pytest.mark.parametrize("backend", BACKENDS)
def test_bad_input_clear_error(make, match, backend):
    p = ball_points(100, seed=5).astype(np.float64)
    with pytest.raises(TriangulationError, match=match):
        triangulate(make(p), backend)


def test_bad_options():
    p = ball_points(50)
    with pytest.raises(TriangulationError, match="unknown triangulation back end"):
        triangulate(p, "cgal")
    with pytest.raises(TriangulationError, match="repair must be"):
        triangulate(p, repair="ignore")


@pytest.mark.parametrize("backend", BACKENDS)
def test_duplicates_jittered_and_logged(backend, caplog):
    p = ball_points(1000, seed=6)
    p[10] = p[20]  # exact duplicate
    p[30] = p[40] + np.float32(1e-8)  # near duplicate
    p[50] = p[20]  # triple
    with caplog.at_level(logging.WARNING, logger="adele.tetgrid"):
        tri = triangulate(p, backend)
    assert "near-duplicate" in caplog.text
    check_clean(tri, len(p))
    assert len(tri.unused) == 0 and len(np.unique(tri.tets)) == len(p)
    assert set(tri.jittered.tolist()) == {20, 40, 50} or set(tri.jittered.tolist()) == {10, 30, 50} \
        or len(tri.jittered) == 3
    # jittered positions are exactly representable in float32 (input was float32) and moved slightly
    jp = tri.points[tri.jittered]
    np.testing.assert_array_equal(jp, jp.astype(np.float32).astype(np.float64))
    moved = np.linalg.norm(jp - p[tri.jittered].astype(np.float64), axis=1)
    assert (moved > 0).all() and (moved < 1e-3).all()
    # untouched rows identical
    rest = np.setdiff1d(np.arange(len(p)), tri.jittered)
    np.testing.assert_array_equal(tri.points[rest], p[rest].astype(np.float64))


def test_duplicates_drop_and_raise(caplog):
    p = ball_points(500, seed=7).astype(np.float64)
    p[5] = p[6]
    with caplog.at_level(logging.WARNING, logger="adele.tetgrid"):
        tri = triangulate(p, repair="drop")
    assert "dropping 1 near-duplicate" in caplog.text
    assert tri.unused.tolist() == [6] and "used by no tet" in caplog.text
    check_clean(tri, len(p))
    with pytest.raises(TriangulationError, match="near-duplicate"):
        triangulate(p, repair="raise")


@pytest.mark.parametrize("backend", BACKENDS)
def test_cospherical_lattice(backend, caplog):
    g = np.linspace(0.0, 1.0, 6)
    p = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    with caplog.at_level(logging.WARNING, logger="adele.tetgrid"):
        tri = triangulate(p, backend)
    det = check_clean(tri, len(p))
    assert len(tri.unused) == 0
    assert abs(det.sum() / 6.0 - ConvexHull(tri.points).volume) < 1e-9
    if len(tri.jittered):  # scipy/Qhull emits flat tets on a lattice -> repaired and logged
        assert "flat tets" in caplog.text
        assert np.abs(tri.points - p).max() < 1e-2


def test_timing_logged(caplog):
    with caplog.at_level(logging.INFO, logger="adele.tetgrid"):
        tri = triangulate(ball_points(300))
    assert "tets in" in caplog.text and tri.seconds >= tri.backend_seconds > 0


# --------------------------------------------------------------------------------------------------
# repair_triangulation (warp back end, Warp CPU path here): chaining, input types, the repaired flag


def _tet_set(t):
    return set(map(tuple, np.sort(np.asarray(t), 1).tolist()))


def _scipy_set(p):
    from scipy.spatial import Delaunay

    return _tet_set(Delaunay(np.asarray(p, np.float64)).simplices)


@pytest.mark.slow
def test_repair_triangulation_chains_and_flags(warp_repair_calls):
    import pickle

    from adele.delaunay import warp as dw

    rng = np.random.default_rng(21)
    p = ball_points(600, seed=21)
    full = triangulate(p, "warp")
    assert not full.repaired and isinstance(full.warp_result, dw.WarpResult)  # fast path keeps its WarpResult
    assert not triangulate(p).repaired and triangulate(p).warp_result is None  # scipy
    seen = warp_repair_calls
    p2 = (p + 0.003 * rng.normal(size=p.shape)).astype(np.float32)
    assert _scipy_set(p2) != _tet_set(full.tets)  # the move changes the triangulation
    r1 = dl.repair_triangulation(p2, full)  # a previous Triangulation: its WarpResult is reused
    assert seen[-1] is full.warp_result and r1.repaired and isinstance(r1.warp_result, dw.WarpResult)
    assert r1.tets.dtype == np.int32 and (tet_signed_volumes6(r1.points, r1.tets) > 0).all()
    assert _tet_set(r1.tets) == _scipy_set(p2)
    # torch input (points and previous tets), and a WarpResult directly
    p3 = torch.from_numpy(p2 + 0.003 * rng.normal(size=p.shape).astype(np.float32))
    r2 = dl.repair_triangulation(p3, torch.from_numpy(r1.tets))
    assert r2.repaired and _tet_set(r2.tets) == _scipy_set(p3.numpy())
    r3 = dl.repair_triangulation(p3, r2.warp_result)
    assert seen[-1] is r2.warp_result and r3.repaired and _tet_set(r3.tets) == _tet_set(r2.tets)
    # pickling (worker processes) drops the device handle only
    q = pickle.loads(pickle.dumps(r3))
    assert q.warp_result is None and q.repaired and np.array_equal(q.tets, r3.tets) and r3.warp_result is not None
    # when the repair cannot be used, the full triangulation it runs says so
    bad = r3.tets.copy()
    bad[0, 0] = len(p) + 5  # index out of range -> the warp repair refuses (full_fallback=False raises)
    r4 = dl.repair_triangulation(p3, bad)
    assert not r4.repaired and r4.backend == "warp" and _tet_set(r4.tets) == _scipy_set(p3.numpy())
    r5 = dl.repair_triangulation(p3, dl.Triangulation(tets=None, points=p))  # nothing to repair from
    assert not r5.repaired and _tet_set(r5.tets) == _scipy_set(p3.numpy())
    with pytest.raises(TriangulationError, match="NaN"):
        dl.repair_triangulation(np.full((10, 3), np.nan), r3)
