"""Tests of the Warp Delaunay back end (adele.delaunay.warp) and its checker
(adele.delaunay.check): exact predicates vs Python-integer references, agreement with scipy on
random / clustered input, valid output on exactly co-spherical lattices and near-duplicates, incremental
repair vs a fresh scipy triangulation, and checks that the checker and the certification can fail.
Conventions: docs/conventions.md (tets positively oriented, det[b-a, c-a, d-a] > 0)."""

import logging

import numpy as np
import pytest
import torch

from adele.delaunay import check as dc
from adele.delaunay import warp as dw
from adele.delaunay import repair_triangulation, tet_signed_volumes6, triangulate

DEVICES = ["cpu"] + (["cuda:0"] if torch.cuda.is_available() else [])
needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")


def tet_set(t):
    return np.unique(np.sort(np.asarray(t), 1), axis=0)


def same_as_scipy(points, tets):
    from scipy.spatial import Delaunay

    a, b = tet_set(tets), tet_set(Delaunay(points).simplices)
    return a.shape == b.shape and bool((a == b).all())


def lattice(k, lo=0.0, hi=1.0):
    g = np.linspace(lo, hi, k)
    return np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)


def spacing(n):
    return (1.0 / n) ** (1.0 / 3.0)


# ------------------------------------------------------------------------------------------------
# predicates


def test_predicates_match_exact_integer_reference():
    rng = np.random.default_rng(0)
    # exactly degenerate subsets (lattice: coplanar and co-spherical 4- and 5-tuples), nearly
    # degenerate ones (lattice + 1e-13 noise) and random points
    pts = np.concatenate([lattice(4), lattice(4) + 1e-13 * rng.normal(size=(64, 3)), rng.random((64, 3))])
    dl = dw.WarpDelaunay(pts, device="cpu")
    q = dl.snapped()
    assert (q == np.rint(q)).all() and q.min() >= 0 and q.max() < 2.0 ** dw.QBITS
    n = len(pts)
    idx4 = np.concatenate([rng.integers(0, 64, (300, 4)), rng.integers(0, n, (300, 4))])
    idx4 = idx4[[len(set(r)) == 4 for r in idx4]]
    ref_o = np.array([dc.orient_exact(q, *r) for r in idx4])
    np.testing.assert_array_equal(dl.predicate(idx4, 0), ref_o)
    np.testing.assert_array_equal(dl.predicate(idx4, 3), ref_o)
    assert (ref_o == 0).sum() > 20 and (ref_o != 0).sum() > 100  # both cases exercised
    # insphere on positive tets, with a fifth point
    pos = idx4[ref_o != 0].copy()
    neg = ref_o[ref_o != 0] < 0
    pos[neg, 2], pos[neg, 3] = pos[neg, 3].copy(), pos[neg, 2].copy()
    pool = np.concatenate([np.arange(64), rng.integers(0, n, 64)])
    e = rng.choice(pool, len(pos))
    keep = np.array([e[i] not in pos[i] for i in range(len(pos))])
    idx5 = np.c_[pos, e][keep]
    ref_d = np.array([dc.insphere_det_exact(q, *r) for r in idx5])
    ref_s = np.array([dc.insphere_sos_exact(q, *r) for r in idx5])
    np.testing.assert_array_equal(dl.predicate(idx5, 2), ref_d)
    np.testing.assert_array_equal(dl.predicate(idx5, 1), ref_s)
    assert (ref_d == 0).sum() > 10  # co-spherical 5-tuples decided by the symbolic perturbation
    assert set(ref_s.tolist()) == {-1, 1}


def test_insphere_sign_convention():
    # regular tet around the origin, plus its centre and a far point
    pts = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1], [0, 0, 0], [5, 5, 5.0]])
    dl = dw.WarpDelaunay(pts, device="cpu")
    t = [0, 1, 2, 3]
    if dl.predicate(np.array([t]), 0)[0] < 0:
        t = [0, 1, 3, 2]
    assert dl.predicate(np.array([t]), 0)[0] == 1
    np.testing.assert_array_equal(dl.predicate(np.array([t + [4], t + [5]]), 1), [1, -1])


# ------------------------------------------------------------------------------------------------
# full triangulation


@pytest.mark.parametrize("method", ["waves", "stars"])
@pytest.mark.parametrize("device", DEVICES)
def test_random_matches_scipy(device, method):
    rng = np.random.default_rng(1)
    p = rng.random((1500, 3))
    res = dw.triangulate_warp(p, device=device, method=method)
    assert res.certified and len(res.missing) == 0 and res.tets.dtype == np.int32
    assert ("waves" in res.stage_seconds) == (method == "waves")
    rep = dc.check_triangulation(p, res.tets, compare_scipy=True, expect_same_as_scipy=True)
    assert rep.ok, rep.summary()
    assert rep.stats["same_count"] and rep.stats["sphere_checked"] == 1000


def test_front_end_ball_with_cage_float32():
    # the TetGrid layout: uniform points in the ball of radius 0.6 plus a random shell just outside
    rng = np.random.default_rng(2)
    d = rng.normal(size=(1200, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    inner = d[:1000] * 0.6 * rng.random(1000)[:, None] ** (1 / 3)
    cage = d[1000:] * 0.6 * (1.05 + 0.03 * rng.random(200))[:, None]
    p = np.concatenate([cage, inner]).astype(np.float32)
    tri = triangulate(p, "warp")
    assert tri.backend == "warp" and tri.tets.dtype == np.int32 and tri.attempts == 1
    assert (tet_signed_volumes6(tri.points, tri.tets) > 0).all() and len(tri.unused) == 0
    assert same_as_scipy(tri.points, tri.tets)


def test_clustered_matches_scipy():
    rng = np.random.default_rng(3)
    c = rng.random((4, 3))
    p = np.concatenate([c[i] + 0.01 * (i + 1) * rng.normal(size=(300, 3)) for i in range(4)])
    res = dw.triangulate_warp(p, device="cpu")
    rep = dc.check_triangulation(p, res.tets, expect_same_as_scipy=True)
    assert rep.ok, rep.summary()


def test_exact_lattice_cospherical():
    # every unit cube has 8 co-spherical corners and every lattice plane is coplanar: the symbolic
    # perturbation picks one valid triangulation, without flat tets (scipy/Qhull emits flat ones here)
    p = lattice(6)
    res = dw.triangulate_warp(p, device="cpu")
    assert res.certified
    np.testing.assert_array_equal(tet_set(res.tets), tet_set(dw.triangulate_warp(p, device="cpu", method="stars").tets))
    rep = dc.check_triangulation(p, res.tets, compare_scipy=True)
    assert rep.ok, rep.summary()
    det = tet_signed_volumes6(p, res.tets)
    cell = 0.2**3
    assert det.min() > 0.5 * cell  # no sliver: every tet has volume >= cell / 6 (det >= cell)
    assert len(res.tets) == 6 * 5**3  # 6 tets per cube (empty spheres through 8 corners)
    # the integer lattice (exactly representable coordinates) too
    p2 = lattice(5, 0.0, 4.0)
    r2 = dw.triangulate_warp(p2, device="cpu")
    assert dc.check_triangulation(p2, r2.tets).ok and len(r2.tets) == 6 * 4**3


def test_nearly_cospherical_lattice_front_end(caplog):
    # co-spherical to within 1e-12: valid for the snapped points, slivers flagged by the front end
    rng = np.random.default_rng(4)
    p = lattice(6) + 1e-12 * rng.normal(size=(216, 3))
    res = dw.triangulate_warp(p, device="cpu")
    assert res.certified and (tet_signed_volumes6(p, res.tets) > 0).all()
    with caplog.at_level(logging.WARNING, logger="adele.tetgrid"):
        tri = triangulate(p, "warp")
    rep = dc.check_triangulation(tri.points, tri.tets)
    assert rep.ok, rep.summary()


def test_sphere_points_and_centre_large_star():
    # 300 points on a sphere and its centre: the centre's star has ~600 tets, more than the first
    # pass's open-edge list allows (exercises the large-capacity retry); all 301 points co-spherical in 5s
    rng = np.random.default_rng(5)
    d = rng.normal(size=(300, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    p = np.concatenate([d, [[0.0, 0.0, 0.0]]])
    res = dw.triangulate_warp(p, device="cpu", method="stars")
    rep = dc.check_triangulation(p, res.tets, sample=2000)
    assert rep.ok, rep.summary()
    assert (res.tets == 300).any(1).sum() > 4 * dw.LINK_CAP + 64
    np.testing.assert_array_equal(tet_set(res.tets), tet_set(dw.triangulate_warp(p, device="cpu").tets))


def test_near_duplicates_and_duplicates(caplog):
    rng = np.random.default_rng(6)
    p = rng.random((800, 3))
    p[10] = p[20] + 1e-10  # near duplicate: distinct for the exact predicates
    res = dw.triangulate_warp(p, device="cpu")
    rep = dc.check_triangulation(p, res.tets, expect_same_as_scipy=True)
    assert rep.ok, rep.summary()
    # exact duplicates are reported as missing by the back end and left out
    p[30] = p[40]
    p[50] = p[40]
    res = dw.triangulate_warp(p, device="cpu")
    assert sorted(res.missing.tolist()) == [40, 50] or sorted(res.missing.tolist()) == [30, 50] \
        or len(res.missing) == 2
    assert not np.isin(res.tets, res.missing).any()
    # through the front end (dup check disabled, so the back end's report drives the jitter)
    with caplog.at_level(logging.WARNING, logger="adele.tetgrid"):
        tri = triangulate(p, "warp", dup_tol=0.0)
    assert "left out by the back end" in caplog.text and len(tri.jittered) == 2
    assert len(tri.unused) == 0 and (tet_signed_volumes6(tri.points, tri.tets) > 0).all()
    # with the default near-duplicate check the front end jitters them first
    tri = triangulate(p, "warp")
    assert len(tri.jittered) >= 3 and dc.check_triangulation(tri.points, tri.tets).ok


def test_front_end_fast_path_checks_on_device():
    from adele.delaunay import frontend as dlm

    rng = np.random.default_rng(13)
    p = rng.random((1000, 3))
    tri = triangulate(p, "warp")
    assert "warp_waves" in tri.stage_seconds and tri.attempts == 1  # one warp run, checks on the device
    # the device near-duplicate count agrees with the front end's cKDTree check
    diag = float(np.linalg.norm(p.max(0) - p.min(0)))
    for k, d in ((5, 1e-9), (17, 5e-8), (300, 2e-7)):
        p[k] = p[k + 1] + d * diag * np.array([0.6, 0.0, 0.8])
    for tol in (1e-7, 3e-7):
        dl = dw.WarpDelaunay(p, device="cpu")
        assert dl.count_near_duplicates(tol * diag) == len(dlm._near_duplicates(p, tol * diag)) > 0
    # flat / inverted tets for the input positions are counted on the device like the front end does
    dl = dw.WarpDelaunay(p, device="cpu")
    t = dw.triangulate_dl(dl, flat_tol=1e-12)
    det = tet_signed_volumes6(p, t.tets)
    assert t.info["real_nonpositive"] == int((det <= 0).sum())
    flat = dlm._flat_mask(p, t.tets, np.abs(det), 1e-3, diag) & (det > 0)
    assert dl.real_orientation(t.tets_wp, 1e-3)[1] == int(flat.sum()) > 0


def test_bad_input():
    with pytest.raises(ValueError, match=r"\[N,3\]"):
        dw.WarpDelaunay(np.zeros((10, 2)), device="cpu")
    with pytest.raises(ValueError, match="at least 5"):
        dw.WarpDelaunay(np.random.default_rng(0).random((4, 3)), device="cpu")


# ------------------------------------------------------------------------------------------------
# repair


@pytest.mark.parametrize("method", ["cavity", "stars"])
@pytest.mark.parametrize("device", DEVICES)
def test_repair_small_move_matches_fresh_scipy(device, method):
    rng = np.random.default_rng(7)
    n = 1500
    p = rng.random((n, 3))
    old = dw.triangulate_warp(p, device=device).tets
    p2 = p + 0.01 * spacing(n) * rng.normal(size=p.shape)
    res = dw.repair(p2, old, device=device, method=method, full_fallback=False)
    assert res.repaired and res.fallback is None and res.certified
    if method == "cavity":
        assert res.info["method"] == "cavity" and 0 < res.info["new_tets"] < len(old) // 4
    else:
        assert 0 < res.n_recomputed < n
    assert same_as_scipy(p2, res.tets)
    assert not same_as_scipy(p2, old)  # the move did change the triangulation


def test_repair_no_move_and_large_move():
    rng = np.random.default_rng(8)
    n = 1000
    p = rng.random((n, 3))
    old = dw.triangulate_warp(p, device="cpu").tets
    res = dw.repair(p, old, device="cpu")
    assert res.repaired and res.n_recomputed == 0 and res.passes == 0
    np.testing.assert_array_equal(res.tets, old)
    # a move of 0.3 spacings inverts tets and moves hull points; still equal to a fresh triangulation
    p3 = p + 0.3 * spacing(n) * rng.normal(size=p.shape)
    assert (tet_signed_volumes6(p3, old) <= 0).any()
    for method in ("cavity", "stars"):
        res = dw.repair(p3, old, device="cpu", method=method, full_fallback=False)
        assert res.certified and same_as_scipy(p3, res.tets)
    # chained repairs kept on the device, reusing the certified face adjacency
    r1 = dw.repair(p3, dw.triangulate_warp(p, device="cpu", download=False), device="cpu", download=False)
    assert r1.tets is None and r1.nb is not None
    p4 = p3 + 0.01 * spacing(n) * rng.normal(size=p.shape)
    r2 = dw.repair(p4, r1, device="cpu")
    assert r2.certified and same_as_scipy(p4, r2.tets)


def test_repair_from_scipy_tets_and_front_end():
    # previous tets from another back end (scipy, negatively oriented half of them) are accepted
    from scipy.spatial import Delaunay

    rng = np.random.default_rng(9)
    n = 1000
    p = rng.random((n, 3)).astype(np.float32)
    old = Delaunay(p.astype(np.float64)).simplices
    p2 = (p + 0.02 * spacing(n) * rng.normal(size=p.shape)).astype(np.float32)
    tri = repair_triangulation(p2, old)
    assert tri.backend == "warp" and tri.tets.dtype == np.int32
    assert (tet_signed_volumes6(tri.points, tri.tets) > 0).all()
    assert same_as_scipy(tri.points, tri.tets)


def test_warp_log_lines_name_stages_and_counts(caplog):
    # a slow rebuild in a training log must say where its time went: the stages and the counts behind them
    import re

    rng = np.random.default_rng(4)
    n = 800
    p = rng.random((n, 3))
    with caplog.at_level(logging.INFO, logger="adele.tetgrid"):
        tri = triangulate(p, "warp")
        p2 = p + 0.05 * spacing(n) * rng.normal(size=p.shape)
        rep = repair_triangulation(p2, tri)
    assert rep.repaired
    full = [r.getMessage() for r in caplog.records if r.getMessage().startswith("triangulate[warp]: 800 points")]
    fix = [r.getMessage() for r in caplog.records if r.getMessage().startswith("repair_triangulation[warp]")]
    assert len(full) == 1 and len(fix) == 1, caplog.text
    assert re.search(r"; (\w+ [0-9.]+, )*waves [0-9.]+.*waves \d+, apex_searches \d+.*grid \d+x\d+x\d+\)$", full[0]), full[0]
    assert re.search(r"; setup [0-9.]+.*check [0-9.]+.*waves \d+.*removed_tets \d+, new_tets \d+.*grid \d+x\d+x\d+\)$",
                     fix[0]), fix[0]


@pytest.mark.parametrize("device", DEVICES)
def test_repair_points_moved_out_of_their_star(device):
    """Points moved by several spacings land in kept tets far from the cavity, which the refill leaves
    them out of; the conflict-region pass inserts them (no star recomputation, same tets as scipy). With
    that pass off, "auto" falls to the stars, and past max_star_fraction to a full rebuild."""
    rng = np.random.default_rng(12)
    n = 3000
    p = rng.random((n, 3))
    old = dw.triangulate_warp(p, device=device).tets
    for k in (1.0, 4.0):
        p2 = p.copy()
        idx = rng.choice(n, 20, replace=False)
        p2[idx] += k * spacing(n) * rng.normal(size=(20, 3))
        res = dw.repair(p2, old, device=device)
        assert res.repaired and res.fallback is None and res.certified
        assert res.info["method"] == "cavity" and res.info["left_out_passes"] >= 1 and res.n_recomputed == 0
        assert same_as_scipy(p2, res.tets)
    stars = dw.repair(p2, old, device=device, max_left_out=0, max_star_fraction=1.0)
    assert stars.fallback is None and stars.n_recomputed > 0 and same_as_scipy(p2, stars.tets)
    full = dw.repair(p2, old, device=device, max_left_out=0, max_star_fraction=0.0)
    assert not full.repaired and "full rebuild is cheaper" in full.fallback and same_as_scipy(p2, full.tets)


def test_repair_with_unused_point_inserts_it():
    # previous tets that leave a point out: the repair inserts it (its star is recomputed)
    rng = np.random.default_rng(10)
    p = rng.random((600, 3))
    old = dw.triangulate_warp(p[:-1], device="cpu").tets
    res = dw.repair(p, old, device="cpu")
    assert res.repaired and res.fallback is None and same_as_scipy(p, res.tets)


# ------------------------------------------------------------------------------------------------
# the checker and the certification can fail


def test_checker_and_certification_detect_corruption():
    rng = np.random.default_rng(11)
    p = rng.random((400, 3))
    t = dw.triangulate_warp(p, device="cpu").tets
    assert dc.check_triangulation(p, t).ok
    dl = dw.WarpDelaunay(p, device="cpu")
    assert dl.certify(wp_tets(t, dl))[0]

    inv = t.copy()
    inv[5, [2, 3]] = inv[5, [3, 2]]  # one inverted tet
    rep = dc.check_triangulation(p, inv)
    assert not rep.ok and rep.stats["nonpositive"] == 1
    assert not dl.certify(wp_tets(inv, dl))[0]

    nb = dl.adjacency(wp_tets(t, dl))[0].numpy().reshape(-1, 4)
    hull_tet = int(np.flatnonzero((nb < 0).any(1))[0])
    inner_tet = int(np.flatnonzero((nb >= 0).all(1))[0])
    for k in (hull_tet, inner_tet):  # a missing tet: a dent in the hull or a closed interior hole
        hole = np.delete(t, k, axis=0)
        rep = dc.check_triangulation(p, hole)
        assert not rep.ok and rep.stats["volume_rel_err"] > 1e-9
        assert not dl.certify(wp_tets(hole, dl))[0]

    rep = dc.check_triangulation(p, np.concatenate([t, t[:1]]))  # a tet listed twice
    assert not rep.ok and any("twice" in e for e in rep.errors)

    # the old connectivity after a point moved: no longer Delaunay (empty-sphere check, full sample)
    p2 = p.copy()
    inner = np.flatnonzero(((p - 0.5) ** 2).sum(1) < 0.05)[0]
    p2[inner] += 0.3 * spacing(400) * np.array([1.0, 0.5, -0.3])
    rep = dc.check_triangulation(p2, t, sample=len(t))
    assert not rep.ok and rep.stats["sphere_violations"] > 0
    dl2 = dw.WarpDelaunay(p2, device="cpu")
    ok, info = dl2.certify(wp_tets(t, dl2))
    assert not ok and info["violations"] > 0


def wp_tets(t, dl):
    from adele.ops._wp import wp

    return wp.array(np.ascontiguousarray(t, dtype=np.int32), dtype=wp.vec4i, device=dl.device)


# ------------------------------------------------------------------------------------------------
# CUDA


@needs_cuda
def test_cpu_cuda_agree():
    rng = np.random.default_rng(12)
    p = rng.random((2000, 3))
    a = dw.triangulate_warp(p, device="cpu").tets
    b = dw.triangulate_warp(p, device="cuda:0").tets
    np.testing.assert_array_equal(a, b)  # deterministic: same tets in the same order
    p2 = p + 0.01 * spacing(2000) * rng.normal(size=p.shape)
    ra, rb = dw.repair(p2, a, device="cpu"), dw.repair(p2, a, device="cuda:0")
    assert rb.certified and rb.info.get("method") == "cavity"
    np.testing.assert_array_equal(tet_set(ra.tets), tet_set(rb.tets))


@pytest.mark.parametrize("device", DEVICES)
def test_adaptive_grid_refines_crowded_cells_same_tets(device):
    """adaptive=True shrinks the cells when the occupancy points see (point-weighted) is far above the
    bounding box's mean -- points in a thin band around a sphere, as a trained grid's -- and the
    triangulation and its repair are the same as with the bounding-box grid (and as scipy's)."""
    rng = np.random.default_rng(3)
    d = rng.normal(size=(3200, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    pts = np.concatenate([d * (0.35 + 0.01 * rng.random(3200))[:, None], rng.random((800, 3)) - 0.5])
    a = dw.triangulate_warp(pts, device=device, adaptive=False)
    b = dw.triangulate_warp(pts, device=device, adaptive=True)
    assert "grid_passes" not in a.info
    passes = b.info["grid_passes"]
    assert len(passes) == 2 and passes[0][2] > dw.CROWDED_SEEN * 7.0 and passes[-1][2] < passes[0][2] / 2
    assert passes[-1][1] <= 2 * dw.CROWDED_CELLS_PER_POINT * len(pts)
    assert np.prod(b.info["grid_dims"]) > np.prod(a.info["grid_dims"])
    assert a.certified and b.certified and same_as_scipy(pts, b.tets)
    np.testing.assert_array_equal(tet_set(a.tets), tet_set(b.tets))
    moved = pts + 2e-4 * rng.normal(size=pts.shape)
    ra = dw.repair(moved, a.tets, device=device, adaptive=False)
    rb = dw.repair(moved, b.tets, device=device, adaptive=True)
    assert ra.certified and rb.certified and same_as_scipy(moved, rb.tets)
    np.testing.assert_array_equal(tet_set(ra.tets), tet_set(rb.tets))


def test_adaptive_grid_environment_default(monkeypatch):
    """The adaptive grid is every caller's default (the tet grid's rebuilds too); ADELE_DELAUNAY_ADAPTIVE=0
    turns it off; an explicit argument wins; a bad value is refused by name. Uniform points keep the
    bounding box's grid (one counting pass), crowded ones get finer cells."""
    rng = np.random.default_rng(4)
    d = rng.normal(size=(3000, 3))
    pts = np.concatenate([d / np.linalg.norm(d, axis=1, keepdims=True) * 0.35, rng.random((300, 3)) - 0.5])
    monkeypatch.delenv("ADELE_DELAUNAY_ADAPTIVE", raising=False)
    crowded = dw.WarpDelaunay(pts, device="cpu")
    assert len(crowded.grid_passes) == 2 and crowded.ncell > dw.WarpDelaunay(pts, device="cpu", adaptive=False).ncell
    assert crowded.ncell <= 2 * dw.CROWDED_CELLS_PER_POINT * len(pts)
    uni = rng.random((1800, 3))
    kept = dw.WarpDelaunay(uni, device="cpu")
    assert len(kept.grid_passes) == 1 and kept.grid_passes[0][2] < dw.CROWDED_SEEN * 7.0
    assert kept.dims == dw.WarpDelaunay(uni, device="cpu", adaptive=False).dims
    monkeypatch.setenv("ADELE_DELAUNAY_ADAPTIVE", "1")
    assert len(dw.WarpDelaunay(pts, device="cpu").grid_passes) == 2
    assert dw.WarpDelaunay(pts, device="cpu", adaptive=False).grid_passes == []
    monkeypatch.setenv("ADELE_DELAUNAY_ADAPTIVE", "0")
    assert dw.WarpDelaunay(pts, device="cpu").grid_passes == []
    monkeypatch.setenv("ADELE_DELAUNAY_ADAPTIVE", "yes please")
    with pytest.raises(ValueError, match="ADELE_DELAUNAY_ADAPTIVE"):
        dw.WarpDelaunay(pts, device="cpu")


@pytest.mark.parametrize("adaptive", [pytest.param(False, marks=pytest.mark.slow), True])
def test_cost_diagnostic_replays_the_apex_search(adaptive):
    """benchmarks/diag/diag_delaunay_cost.py copies _find_apex's traversal with counters: it must find the
    same apex for every face (the neighbour across each outward tet face, -1 on the hull), and its
    counters must be consistent (at least one point tested per search that found one)."""
    from benchmarks.diag import diag_delaunay_cost as dc_cost

    rng = np.random.default_rng(5)
    d = rng.normal(size=(1200, 3))
    pts = np.concatenate([d / np.linalg.norm(d, axis=1, keepdims=True) * (0.35 + 0.01 * rng.random((1200, 1))),
                          rng.random((400, 3)) - 0.5])
    res = dw.triangulate_warp(pts, device="cpu", adaptive=adaptive)
    dl = dw.WarpDelaunay(pts, device="cpu", adaptive=adaptive)
    faces = dc_cost.outward_faces(res.tets)
    cnt, rings, best = dc_cost.apex_cost(dl, faces)
    np.testing.assert_array_equal(best, dl.apex(faces))
    assert (best >= 0).mean() > 0.9 and (best == -1).any()  # interior faces and hull faces
    assert (cnt[best >= 0, 1] >= 1).all() and (rings >= 1).all() and (cnt[:, 2] <= cnt[:, 1]).all()


def test_bench_tet_set_comparison_matches_python_sets():
    """benchmarks/bench_delaunay.py counts changed tets and compares with scipy through packed sorted-row
    keys (common_tets / same_tets): they must agree with Python sets of sorted tuples, whatever the vertex
    order inside a tet or the row order, also for vertex ids above 2^16."""
    from benchmarks import bench_delaunay as bd

    rng = np.random.default_rng(3)
    for trial in range(10):
        ids = rng.choice(2_000_000, 40, replace=False)
        rows = {tuple(sorted(rng.choice(ids, 4, replace=False))) for _ in range(300)}
        base = np.array(sorted(rows))
        a = base[rng.random(len(base)) < 0.6]
        b = base[rng.random(len(base)) < 0.6]
        a_perm = np.array([rng.permutation(r) for r in a])[rng.permutation(len(a))]
        want = len({tuple(r) for r in a} & {tuple(r) for r in b})
        assert bd.common_tets(bd.tet_keys(a_perm), bd.tet_keys(b)) == want, trial
    assert bd.same_tets(a_perm, a) and not bd.same_tets(a, a[1:]) and not bd.same_tets(a, b)
