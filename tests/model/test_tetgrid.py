"""Tests of adele.model.tetgrid.TetGrid (CPU): initialisation + cage, rebuild schedule and background
rebuild, densification, pruning (marching-tets invariance), optimiser-state alignment, checkpoints.
Conventions: docs/conventions.md."""

import io
import logging
import math
import time

import numpy as np
import pytest
import torch
from scipy.spatial import ConvexHull

from adele.delaunay import frontend as dl
from adele.model.tetgrid import TetGrid, TriangulationError
from adele.model.tetmesh import GridUpdate, canonical_tets, one_ring_mask, remap_optimizer_state, tet_signed_volumes6, vertex_adjacency
from adele.strategy import refine
from adele.strategy.refine import sample_weighted
from adele.strategy.schedule import is_scheduled

try:  # pure-torch reference marching tets (another helper's file); local fallback below
    from adele.ops.reference.marching_tets import marching_tets_ref as _mt_ref
except Exception:  # pragma: no cover
    _mt_ref = None

TETGEN = dl.tetgen_status()


def small_grid(n=1500, **kw):
    kw.setdefault("seed", 0)
    return TetGrid(n, **kw)


def barycentric(p, t, q):
    """float64 barycentric coordinates [K,4] of points q [K,3] in tets t [K,4] over p [N,3]."""
    p = p.double()
    q = q.double()
    a, b, c, d = (p[t[:, k]] for k in range(4))
    m = torch.stack([b - a, c - a, d - a], -1)  # [K,3,3]
    x = torch.linalg.solve(m, (q - a)[..., None])[..., 0]
    return torch.cat([1 - x.sum(1, keepdim=True), x], 1)


# ----------------------------------------------------------------------------------------- init


@pytest.mark.parametrize("roi", ["sphere", "cube"])
def test_init_cage_and_triangulation(roi):
    g = small_grid(2000, roi=roi, radius=0.6, half_extent=0.5)
    n = g.num_points
    assert g.points.dtype == torch.float32 and g.points.shape == (n, 3) and g.points.requires_grad
    assert g.num_free == 2000 and g.is_cage.sum() == g.n_cage and g.is_cage[: g.n_cage].all()
    free = g.points.detach()[g.n_cage:].double()
    cage = g.points.detach()[: g.n_cage].double()
    if roi == "sphere":
        assert free.norm(dim=1).max() <= 0.6 and cage.norm(dim=1).min() > 0.6
    else:
        assert free.abs().max() <= 0.5 and cage.abs().max(1).values.min() > 0.5
    # tets: int32, positive, every point used, volume = hull volume = hull of the cage
    assert g.tets.dtype == torch.int32 and g.num_tets > 0
    det = tet_signed_volumes6(g.points, g.tets)
    assert (det > 0).all()
    assert torch.unique(g.tets).numel() == n
    pts = g.points.detach().double().numpy()
    hull = ConvexHull(pts)
    assert abs(det.sum().item() / 6 - hull.volume) < 1e-6 * hull.volume
    assert set(np.unique(hull.simplices).tolist()) <= set(range(g.n_cage)), "a free point lies on the hull"
    # ROI is inside the cage hull: every hull plane is farther than the ROI from the centre
    off = -hull.equations[:, 3]
    roi_reach = 0.6 if roi == "sphere" else 0.5 * math.sqrt(3)
    if roi == "sphere":
        assert off.min() > roi_reach
    else:  # cube: the hull contains the ROI corners
        corners = np.array([[x, y, z] for x in (-.5, .5) for y in (-.5, .5) for z in (-.5, .5)])
        assert (hull.equations[:, :3] @ corners.T + hull.equations[:, 3:] < 0).all()


def test_init_seeded():
    a, b, c = small_grid(500, seed=3), small_grid(500, seed=3), small_grid(500, seed=4)
    assert torch.equal(a.points, b.points) and torch.equal(a.tets, b.tets)
    assert not torch.equal(a.points, c.points)


def test_init_bad_args():
    with pytest.raises(ValueError, match="roi"):
        TetGrid(10, roi="torus", build=False)
    with pytest.raises(ValueError, match="background"):
        TetGrid(10, background="gpu", build=False)
    with pytest.raises(ValueError, match="cage_points"):
        TetGrid(10, cage_points=4, build=False)


def test_from_config():
    from dataclasses import dataclass

    @dataclass
    class Cfg:
        n_init: int = 300
        roi: str = "sphere"
        radius: float = 0.5
        cage_points: int = 200
        backend: str = "scipy"
        rebuild_every: int = 7
        background_rebuild: bool = False
        grad_ema_decay: float = 0.8
        seed: int = 1

    g = TetGrid.from_config(Cfg())
    assert g.n_cage == 200 and g.num_free == 300 and g.rebuild_every == 7 and g.grad_ema_decay == 0.8


# ----------------------------------------------------------------------------------------- cage / clamp


def test_force_cage_positive_and_grad_hook():
    g = small_grid(400)
    sdf = (g.points.norm(dim=1) - 0.3) * -1.0  # negative outside: cage would be "inside"
    out = g.force_cage_positive(sdf, min_value=0.01)
    assert (out[: g.n_cage] >= 0.01).all() and torch.equal(out[g.n_cage:], sdf[g.n_cage:])
    out.sum().backward()
    assert g.points.grad is not None
    assert (g.points.grad[: g.n_cage] == 0).all() and (g.points.grad[g.n_cage:].abs().sum(1) > 0).all()
    with pytest.raises(ValueError, match="rows"):
        g.force_cage_positive(sdf[:-1])


def test_clamp_restores_cage_and_projects():
    g = small_grid(400)
    opt = torch.optim.AdamW(g.param_groups(lr=0.5, weight_decay=0.5))
    cage0 = g.points.detach()[: g.n_cage].clone()
    (-(g.points ** 2).sum()).backward()  # pushes every point outwards
    opt.step()
    assert not torch.equal(g.points.detach()[: g.n_cage], cage0)  # weight decay moved the cage ...
    g.clamp_()
    assert torch.equal(g.points.detach()[: g.n_cage], cage0)  # ... clamp_ restores it
    r = g.points.detach()[g.n_cage:].norm(dim=1)
    assert r.max() <= 0.6 * (1 + 1e-6) and (r > 0.6 * (1 - 1e-6)).sum() > 0
    gc = small_grid(300, roi="cube", half_extent=0.4)
    with torch.no_grad():
        gc.points[gc.n_cage:] *= 3
    gc.clamp_()
    assert gc.points.detach()[gc.n_cage:].abs().max() <= 0.4


# ----------------------------------------------------------------------------------------- rebuild


def test_rebuild_schedule():
    g = small_grid(500, rebuild_every=5)
    v0 = g.tets_version
    did = [g.maybe_rebuild(it) for it in range(0, 11)]
    assert did == [None, None, None, None, None, "sync", None, None, None, None, "sync"]
    assert g.tets_version == v0 + 2 and g.last_rebuild_iteration == 10
    g.grad_ema.fill_(1.0)
    refine.densify(g, 0.1, rebuild=False)
    assert g.needs_rebuild
    assert g.maybe_rebuild(11) == "sync" and not g.needs_rebuild
    assert torch.unique(g.tets).numel() == g.num_points


def test_rebuild_follows_moved_points():
    g = small_grid(800)
    with torch.no_grad():
        g.points[g.n_cage:] += 0.05 * torch.randn(g.num_free, 3, generator=torch.Generator().manual_seed(0))
    g.clamp_()
    assert (tet_signed_volumes6(g.points, g.tets) <= 0).any()  # stale connectivity is now invalid
    g.rebuild()
    assert (tet_signed_volumes6(g.points, g.tets) > 0).all()


def test_rebuild_jitters_duplicates_and_writes_back(caplog):
    g = small_grid(600)
    with torch.no_grad():
        g.points[g.n_cage + 5] = g.points[g.n_cage + 9]
    with caplog.at_level(logging.INFO, logger="adele.tetgrid"):
        tri = g.rebuild()
    assert "near-duplicate" in caplog.text and "rebuild #" in caplog.text
    assert len(tri.jittered) == 1
    assert not torch.equal(g.points[g.n_cage + 5], g.points[g.n_cage + 9])
    np.testing.assert_array_equal(g.points.detach().double().numpy(), tri.points)
    assert (tet_signed_volumes6(g.points, g.tets) > 0).all() and torch.unique(g.tets).numel() == g.num_points


def test_rebuild_nan_clear_error():
    g = small_grid(300)
    with torch.no_grad():
        g.points[g.n_cage + 3, 1] = float("nan")
    with pytest.raises(TriangulationError, match="NaN"):
        g.rebuild()


def _wait(g, timeout=60.0):
    t0 = time.time()
    while g.background_in_flight and time.time() - t0 < timeout:
        if g.poll_background_rebuild():
            return True
        time.sleep(0.01)
    return False


def test_background_rebuild_thread_swap_and_fallback(caplog):
    g = small_grid(1500, rebuild_every=2, background="thread")
    v0 = g.tets_version
    assert g.maybe_rebuild(1) is None
    assert g.maybe_rebuild(2) == "started" and g.background_in_flight
    assert g.maybe_rebuild(2) is None or g.background_in_flight is False  # no second job
    with torch.no_grad():  # tiny motion while the worker runs: its tets stay valid
        g.points[g.n_cage:] += 1e-6
    assert _wait(g)
    assert g.tets_version == v0 + 1 and (tet_signed_volumes6(g.points, g.tets) > 0).all()
    # large motion -> swapped tets would be inverted -> synchronous fallback
    assert g.start_background_rebuild()
    with torch.no_grad():
        g.points[g.n_cage:] += 0.05 * torch.randn(g.num_free, 3, generator=torch.Generator().manual_seed(1))
    g.clamp_()
    with caplog.at_level(logging.WARNING, logger="adele.tetgrid"):
        assert g.poll_background_rebuild(wait=True)
    assert "synchronous fallback" in caplog.text
    assert (tet_signed_volumes6(g.points, g.tets) > 0).all() and torch.unique(g.tets).numel() == g.num_points
    # vertex-set change while in flight -> result discarded, grid rebuilt synchronously by densify
    assert g.start_background_rebuild()
    g.grad_ema.fill_(1.0)
    refine.densify(g, 0.05)
    assert not g.background_in_flight and (tet_signed_volumes6(g.points, g.tets) > 0).all()
    g.close()


@pytest.mark.parametrize("backend", ["scipy"] + (["tetgen"] if TETGEN["usable"] else []))
def test_background_rebuild_process(backend):
    g = small_grid(800, backend=backend, background="process")
    assert g.start_background_rebuild()
    assert _wait(g, timeout=120)
    assert g.tets_version == 2 and (tet_signed_volumes6(g.points, g.tets) > 0).all()
    assert g.last_triangulation.backend == backend
    g.close()


# ----------------------------------------------------------------------------------------- densify


def test_grad_ema():
    g = small_grid(300, grad_ema_decay=0.75)
    gen = torch.Generator().manual_seed(0)
    ref = torch.zeros(g.num_points)
    for _ in range(3):
        w = torch.randn(g.num_points, 3, generator=gen)
        g.points.grad = None
        (g.points * w).sum().backward()
        refine.accumulate_grad_stats(g)
        mag = w.norm(dim=1)
        mag[: g.n_cage] = 0
        ref = 0.75 * ref + 0.25 * mag
    torch.testing.assert_close(g.grad_ema, ref, rtol=1e-6, atol=1e-7)
    assert g.n_grad_accum == 3


def test_sample_weighted_proportional():
    w = torch.tensor([1.0, 2.0, 3.0, 4.0, 0.0])
    gen = torch.Generator().manual_seed(0)
    counts = torch.zeros(5)
    trials = 4000
    for _ in range(trials):
        counts[sample_weighted(w, 1, gen)] += 1
    assert counts[4] == 0
    expected = w / w.sum() * trials
    assert ((counts - expected).abs() < 4 * expected.sqrt() + 1).all(), counts
    s = sample_weighted(w, 4, gen)  # k == number of positive weights: exactly those
    assert s.tolist() == [0, 1, 2, 3]
    s = sample_weighted(w, 5, gen)
    assert s.tolist() == [0, 1, 2, 3, 4]
    with pytest.raises(ValueError):
        sample_weighted(w, 6, gen)


def test_densify_inside_and_count():
    g = small_grid(1500)
    # gradient statistics only in the +x half space
    with torch.no_grad():
        g.grad_ema[g.n_cage:] = (g.points[g.n_cage:, 0] > 0.1).float() * torch.rand(g.num_free)
    p_old = g.points.detach().clone()
    t_old = g.tets.long().clone()
    w = g.grad_ema[t_old].mean(1)
    n0, m0 = g.num_points, g.num_tets
    upd = refine.densify(g, fraction=0.2, max_points=10 ** 6, generator=torch.Generator().manual_seed(0), rebuild=False)
    k = round(0.2 * m0)
    assert isinstance(upd, GridUpdate) and upd.kind == "densify"
    assert upd.n_before == n0 and upd.n_after == n0 + k == g.num_points and upd.n_inserted == k
    assert torch.equal(upd.index[:n0], torch.arange(n0)) and (upd.index[n0:] == -1).all()
    assert torch.equal(g.points.detach()[:n0], p_old)  # old points untouched
    assert len(torch.unique(upd.parent_tet)) == k  # one point per sampled tet
    assert (w[upd.parent_tet] > 0).all()  # k < #weighted tets: only weighted tets sampled
    newp = g.points.detach()[n0:]
    bary = barycentric(p_old, t_old[upd.parent_tet], newp)
    in_roi = newp.double().norm(dim=1) < 0.6 * (1 - 1e-6)
    assert in_roi.sum() > 0.9 * k
    assert (bary[in_roi] > 0).all(), "new point not strictly inside its sampled tet"
    torch.testing.assert_close(bary[in_roi].float(), upd.barycentric[in_roi], atol=1e-4, rtol=0)
    assert (newp.double().norm(dim=1) <= 0.6 * (1 + 1e-6)).all()  # clamped to the ROI
    assert (g.grad_ema[n0:] == 0).all() and not g.vertex_active[n0:].any()
    # Dirichlet(1,1,1,1): mean 1/4, var 3/80 per coordinate
    b = upd.barycentric.double()
    assert (b.mean(0) - 0.25).abs().max() < 0.03 and (b.var(0) - 3 / 80).abs().max() < 0.01
    g.rebuild()
    assert torch.unique(g.tets).numel() == g.num_points and (tet_signed_volumes6(g.points, g.tets) > 0).all()


def test_densify_max_points_and_uniform_fallback():
    g = small_grid(500)
    n0 = g.num_points
    upd = refine.densify(g, fraction=0.5, max_points=n0 + 17)  # no gradient statistics yet: uniform
    assert upd.n_inserted == 17 and g.num_points == n0 + 17
    upd = refine.densify(g, fraction=0.5, max_points=n0 + 17)
    assert upd.kind == "none" and g.num_points == n0 + 17


# ----------------------------------------------------------------------------------------- prune


def test_one_ring_and_adjacency_bruteforce():
    g = small_grid(300)
    t = g.tets.long().tolist()
    n = g.num_points
    nbr = [set() for _ in range(n)]
    for tet in t:
        for a in tet:
            nbr[a].update(x for x in tet if x != a)
    indptr, idx = vertex_adjacency(g.tets, n)
    for i in range(n):
        assert idx[indptr[i]:indptr[i + 1]].tolist() == sorted(nbr[i])
    mask = torch.zeros(n, dtype=torch.bool)
    mask[torch.randperm(n, generator=torch.Generator().manual_seed(0))[:10]] = True
    ring = set(torch.nonzero(mask).squeeze(1).tolist())
    for i in list(ring):
        ring |= nbr[i]
    assert set(torch.nonzero(one_ring_mask(g.tets, mask)).squeeze(1).tolist()) == ring


def test_prune_keeps_active_ring_and_cage(caplog):
    g = small_grid(1200)
    with caplog.at_level(logging.WARNING, logger="adele.tetgrid"):
        upd = refine.prune(g)
    assert upd.kind == "none" and "no vertex marked active" in caplog.text
    vis = torch.arange(0, g.num_tets, 37)
    refine.mark_visible(g, torch.cat([vis, torch.tensor([-1, -5])]))
    active = torch.zeros(g.num_points, dtype=torch.bool)
    active[g.tets[vis].long().reshape(-1)] = True
    assert torch.equal(g.vertex_active, active)
    expected = one_ring_mask(g.tets, active)
    expected[: g.n_cage] = True
    pts_old = g.points.detach().clone()
    upd = refine.prune(g)
    assert upd.kind == "prune" and upd.n_after == int(expected.sum()) < upd.n_before
    assert torch.equal(upd.index, torch.nonzero(expected).squeeze(1))
    assert torch.equal(g.points.detach(), pts_old[expected])
    assert g.points.shape[0] == upd.n_after and g.n_cage == int(g.is_cage.sum())
    assert torch.equal(g.points.detach()[: g.n_cage], pts_old[: g.n_cage])
    assert not g.vertex_active.any()  # reset after prune
    assert torch.unique(g.tets).numel() == g.num_points and (tet_signed_volumes6(g.points, g.tets) > 0).all()


def _mt_local(v, t, s):
    """Tiny numpy marching tets (fallback when adele.ops.reference.marching_tets is missing)."""
    v, t, s = v.double().numpy(), t.long().numpy(), s.double().numpy()
    edges = ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))
    verts, faces, ftet, vid = [], [], [], {}

    def vert(a, b):
        a, b = min(a, b), max(a, b)
        if (a, b) not in vid:
            vid[(a, b)] = len(verts)
            verts.append(v[a] + s[a] / (s[a] - s[b]) * (v[b] - v[a]))
        return vid[(a, b)]

    for j, tet in enumerate(t):
        inside = s[tet] < 0
        if inside.all() or not inside.any():
            continue
        cross = [vert(tet[i], tet[k]) for i, k in edges if inside[i] != inside[k]]
        # order the crossing vertices into a polygon around the inside->outside direction
        pc = np.array([verts[c] for c in cross])
        nrm = v[tet][~inside].mean(0) - v[tet][inside].mean(0)
        ctr = pc.mean(0)
        u = pc[0] - ctr
        w = np.cross(nrm, u)
        ang = np.arctan2((pc - ctr) @ w, (pc - ctr) @ u)
        cyc = [cross[i] for i in np.argsort(ang)]
        for k in range(1, len(cyc) - 1):
            faces.append([cyc[0], cyc[k], cyc[k + 1]])
            ftet.append(j)
    return (torch.tensor(np.array(verts)), torch.tensor(faces, dtype=torch.long).reshape(-1, 3),
            torch.tensor(ftet, dtype=torch.long), None)


def _mt(v, t, s, impl):
    if impl == "warp":
        from adele.ops.marching_tets import marching_tets

        m = marching_tets(v.float(), t, s.float())
        return m.verts, m.faces, m.face_tet, m.vert_edge
    if impl == "ref":
        return _mt_ref(v.double(), t, s.double())
    return _mt_local(v, t, s)


def _mesh_signature(points, tets, sdf, impl):
    """Per crossing tet (keyed by its corner positions): set of MT vertex positions + vector area.
    Independent of vertex numbering, tet corner order and quad-split diagonal."""
    verts, faces, face_tet, _ = _mt(points, tets, sdf, impl)
    p = points.double().numpy()
    t = (tets.tets if hasattr(tets, "tets") else tets).long().numpy()
    vv = verts.detach().double().numpy()
    f = faces.long().numpy()
    ft = face_tet.long().numpy()
    area = 0.5 * np.cross(vv[f[:, 1]] - vv[f[:, 0]], vv[f[:, 2]] - vv[f[:, 0]])
    sig = {}
    for fi in range(len(f)):
        key = tuple(sorted(tuple(x) for x in p[t[ft[fi]]].tolist()))
        vs, a = sig.get(key, (frozenset(), np.zeros(3)))
        sig[key] = (vs | frozenset(tuple(x) for x in vv[f[fi]].tolist()), a + area[fi])
    return sig, len(f)


@pytest.mark.parametrize("mt", ["ref", "local", "warp"])
def test_pruning_invariance_marching_tets(mt):
    """Removing vertices whose whole star has one SDF sign leaves the marching-tets mesh unchanged."""
    if mt == "ref" and _mt_ref is None:
        pytest.skip("adele.ops.reference.marching_tets not available")
    if mt == "warp":
        pytest.importorskip("adele.ops.marching_tets")
    g = small_grid(3000 if mt == "ref" else 1500, seed=5)
    sdf_fn = lambda x: x.double().norm(dim=1) - 0.33  # noqa: E731
    sdf = g.force_cage_positive(sdf_fn(g.points.detach()))
    tets = g.topology() if mt == "warp" else g.tets
    sig0, nf0 = _mesh_signature(g.points.detach(), tets, sdf, mt)
    assert nf0 > 100
    _, _, face_tet, _ = _mt(g.points.detach(), tets, sdf, mt)
    refine.mark_visible(g, face_tet)  # every MT face visible
    upd = refine.prune(g)
    assert upd.n_removed > 0.2 * upd.n_before  # plenty of single-sign stars removed
    sdf1 = g.force_cage_positive(sdf_fn(g.points.detach()))
    tets = g.topology() if mt == "warp" else g.tets
    assert mt != "warp" or tets.num_vertices == g.num_points
    sig1, nf1 = _mesh_signature(g.points.detach(), tets, sdf1, mt)
    assert nf1 == nf0 and sig1.keys() == sig0.keys()
    for key in sig0:
        assert sig0[key][0] == sig1[key][0]
        np.testing.assert_allclose(sig0[key][1], sig1[key][1], rtol=1e-9, atol=1e-15)


# ----------------------------------------------------------------------------------------- optimiser


def _adam_steps(g, opt, steps, seed):
    gen = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        w = torch.randn(g.num_points, 3, generator=gen)
        opt.zero_grad()
        (g.points * w).sum().backward()
        refine.accumulate_grad_stats(g)
        opt.step()
        g.clamp_()


def test_optimizer_moments_follow_points():
    g = small_grid(800)
    other = torch.nn.Parameter(torch.zeros(5))
    opt = torch.optim.AdamW(g.param_groups(lr=1e-3) + [{"params": [other], "lr": 1e-2}], betas=(0.9, 0.99))
    g.attach_optimizer(opt)
    _adam_steps(g, opt, 3, 0)
    st = opt.state[g.points]
    key = lambda p: [tuple(r) for r in p.tolist()]  # noqa: E731
    before = {k: (a.clone(), b.clone()) for k, a, b in zip(key(g.points.detach()), st["exp_avg"], st["exp_avg_sq"])}
    step = st["step"].clone()
    upd = refine.densify(g, 0.3)
    assert opt.param_groups[0]["params"][0] is g.points and opt.param_groups[1]["params"][0] is other
    st = opt.state[g.points]
    assert st["exp_avg"].shape == g.points.shape and torch.equal(st["step"], step)
    for i, k in enumerate(key(g.points.detach())):
        if i < upd.n_before:
            assert torch.equal(st["exp_avg"][i], before[k][0]) and torch.equal(st["exp_avg_sq"][i], before[k][1])
        else:
            assert (st["exp_avg"][i] == 0).all() and (st["exp_avg_sq"][i] == 0).all()
    _adam_steps(g, opt, 2, 1)
    st = opt.state[g.points]
    before = {k: (a.clone(), b.clone()) for k, a, b in zip(key(g.points.detach()), st["exp_avg"], st["exp_avg_sq"])}
    refine.mark_visible(g, torch.arange(0, g.num_tets, 50))
    upd = refine.prune(g)
    assert upd.kind == "prune" and upd.n_removed > 0
    st = opt.state[g.points]
    assert st["exp_avg"].shape == g.points.shape and {id(p) for p in opt.state} == {id(g.points)}
    for i, k in enumerate(key(g.points.detach())):
        assert torch.equal(st["exp_avg"][i], before[k][0]) and torch.equal(st["exp_avg_sq"][i], before[k][1])
    _adam_steps(g, opt, 1, 2)  # optimiser keeps working on the new parameter


def test_remap_optimizer_state_sgd_and_errors():
    p = torch.nn.Parameter(torch.randn(6, 3))
    opt = torch.optim.SGD([p], lr=0.1, momentum=0.9)
    (p ** 2).sum().backward()
    opt.step()
    mom = opt.state[p]["momentum_buffer"].clone()
    index = torch.tensor([5, -1, 0, 2])
    q = torch.nn.Parameter(torch.randn(4, 3))
    remap_optimizer_state(opt, p, q, index)
    nb = opt.state[q]["momentum_buffer"]
    assert torch.equal(nb[0], mom[5]) and (nb[1] == 0).all() and torch.equal(nb[2], mom[0]) and torch.equal(nb[3], mom[2])
    assert p not in opt.state and opt.param_groups[0]["params"][0] is q
    with pytest.raises(ValueError, match="not in the optimizer"):
        remap_optimizer_state(opt, p, q, index)


# ----------------------------------------------------------------------------------------- checkpoint


def test_checkpoint_round_trip_exact():
    g = small_grid(900, seed=2)
    opt = torch.optim.AdamW(g.param_groups())
    g.attach_optimizer(opt)
    _adam_steps(g, opt, 2, 0)
    refine.densify(g, 0.2)
    refine.mark_visible(g, torch.arange(0, g.num_tets, 3))
    refine.prune(g)
    refine.mark_visible(g, torch.arange(0, g.num_tets, 11))
    _adam_steps(g, opt, 1, 1)
    g.maybe_rebuild(100)
    buf = io.BytesIO()
    torch.save({"grid": g.state_dict(), "opt": opt.state_dict()}, buf)
    buf.seek(0)
    ck = torch.load(buf, weights_only=True)
    h = TetGrid(50, seed=9, cage_points=40, build=False)
    h.load_state_dict(ck["grid"])
    for name in ("points", "tets", "cage_positions", "grad_ema", "vertex_active"):
        a, b = getattr(g, name), getattr(h, name)
        assert a.dtype == b.dtype and torch.equal(a.detach(), b.detach()), name
    assert torch.equal(g.is_cage, h.is_cage)
    for k in ("n_cage", "tets_version", "n_rebuilds", "n_densify", "n_prune", "n_grad_accum",
              "last_rebuild_iteration", "roi", "radius", "center", "grad_ema_decay", "seed", "needs_rebuild"):
        assert getattr(g, k) == getattr(h, k), k
    # optimiser resumes identically, and the densify generator continues identically
    opt_h = torch.optim.AdamW(h.param_groups())
    opt_h.load_state_dict(ck["opt"])
    h.attach_optimizer(opt_h)
    _adam_steps(g, opt, 1, 7)
    _adam_steps(h, opt_h, 1, 7)
    assert torch.equal(g.points, h.points)
    ug, uh = refine.densify(g, 0.1), refine.densify(h, 0.1)
    assert torch.equal(ug.parent_tet, uh.parent_tet) and torch.equal(g.points, h.points)
    assert torch.equal(g.tets, h.tets)


def test_is_scheduled():
    its = [i for i in range(0, 3000) if is_scheduled(i, 2000, 200, until=2700)]
    assert its == [2000, 2200, 2400, 2600]
    assert not any(is_scheduled(i, 0, 0) for i in range(10))


# ----------------------------------------------------------------------------------------- incremental repair
# grid.repair (warp back end; the Warp CPU path here): rebuilds that only follow optimiser moves repair the
# previous tets instead of re-triangulating.


def _tet_set(tets):
    return set(map(tuple, np.sort(np.asarray(tets), 1).tolist()))


def _scipy_tets(points):
    from scipy.spatial import Delaunay

    return _tet_set(Delaunay(points.detach().double().numpy()).simplices)


def _move(g, scale, seed):
    with torch.no_grad():
        g.points[g.n_cage:] += scale * torch.randn(g.num_free, 3, generator=torch.Generator().manual_seed(seed))
    g.clamp_()


def _repair_grid(**kw):
    kw.setdefault("cage_points", 200)
    kw.setdefault("backend", "warp")
    return small_grid(kw.pop("n", 700), **kw)


def test_repair_rebuild_matches_scipy_and_logs(caplog):
    g = _repair_grid(repair=True, rebuild_every=3, background="thread")
    assert g.last_rebuild_path == "full"  # the construction has no previous tets
    opt = torch.optim.AdamW(g.param_groups())
    g.attach_optimizer(opt)
    g.points.grad = torch.randn_like(g.points)
    opt.step()
    g.clamp_()
    state = {k: v.clone() for k, v in opt.state[g.points].items()}
    old = _tet_set(g.tets.numpy())
    _move(g, 0.01, 1)
    assert (tet_signed_volumes6(g.points, g.tets) <= 0).any() or _scipy_tets(g.points) != old  # moved enough
    v0, param = g.tets_version, g.points
    with caplog.at_level(logging.INFO, logger="adele.tetgrid"):
        assert g.maybe_rebuild(3) == "sync"  # repair runs synchronously even with a background worker
    assert not g.background_in_flight and g.last_rebuild_path == "repair" and g.tets_version == v0 + 1
    assert "repair_triangulation[warp]" in caplog.text and "(sync, warp, repair)" in caplog.text
    new = _tet_set(g.tets.numpy())
    assert new == _scipy_tets(g.points) and new != old
    assert g.tets.dtype == torch.int32 and (tet_signed_volumes6(g.points, g.tets) > 0).all()
    # optimiser state and the Parameter are untouched by a rebuild; topology follows the new tets
    assert g.points is param and all(torch.equal(state[k], opt.state[g.points][k]) for k in state)
    assert g.topology().num_vertices == g.num_points
    # a second move repairs from the repaired tets
    _move(g, 0.01, 2)
    g.rebuild()
    assert g.last_rebuild_path == "repair" and _tet_set(g.tets.numpy()) == _scipy_tets(g.points)
    g.close()


def test_repair_not_used_after_densify_or_prune(caplog):
    g = _repair_grid(repair=True)
    _move(g, 0.01, 3)
    g.rebuild()
    assert g.last_rebuild_path == "repair"
    g.grad_ema.fill_(1.0)
    caplog.clear()  # the repair above may already be captured when another test raised the log level
    with caplog.at_level(logging.INFO, logger="adele.tetgrid"):
        refine.densify(g, 0.05)  # vertex set changed -> full triangulation
    assert g.last_rebuild_path == "full" and "(sync, warp, full)" in caplog.text
    assert "repair_triangulation" not in caplog.text
    assert _tet_set(g.tets.numpy()) == _scipy_tets(g.points)
    refine.densify(g, 0.05, rebuild=False)
    assert not g.can_repair()
    assert g.maybe_rebuild(1) == "sync" and g.last_rebuild_path == "full"
    refine.mark_visible(g, torch.arange(0, g.num_tets, 97))
    assert refine.prune(g).kind == "prune"
    assert g.last_rebuild_path == "full" and _tet_set(g.tets.numpy()) == _scipy_tets(g.points)
    _move(g, 0.005, 4)
    g.rebuild()
    assert g.last_rebuild_path == "repair" and _tet_set(g.tets.numpy()) == _scipy_tets(g.points)


def test_repair_off_is_the_old_full_path(monkeypatch):
    def boom(*a, **k):
        raise AssertionError("repair_triangulation must not run")

    monkeypatch.setattr(dl, "repair_triangulation", boom)
    for kw in (dict(backend="warp", repair=False), dict(backend="scipy", repair=True)):
        g = _repair_grid(**kw)
        _move(g, 0.01, 5)
        snap = g.points.detach().numpy().copy()
        seed = g.seed + g.n_rebuilds
        g.rebuild()
        assert g.last_rebuild_path == "full"
        full = dl.triangulate(snap, kw["backend"], seed=seed).tets
        assert torch.equal(g.tets, canonical_tets(torch.from_numpy(full)))  # the full build, in canonical form


def test_repair_failure_falls_back_to_full(monkeypatch, caplog):
    g = _repair_grid(repair=True)
    _move(g, 0.01, 6)
    real = dl.repair_triangulation

    def raises(*a, **k):
        raise RuntimeError("simulated warp failure")

    def inverted(points, prev_tets, backend="warp", **k):
        tri = real(points, prev_tets, backend, **k)
        tri.tets = tri.tets.copy()
        tri.tets[0, [0, 1]] = tri.tets[0, [1, 0]]
        return tri

    def internal_fallback(points, prev_tets, backend="warp", download=True, **k):
        return dl.triangulate(points, backend, **k)  # what repair_triangulation does when it cannot repair

    for fake, msg in ((raises, "simulated warp failure"), (inverted, "1 of"), (internal_fallback, "fell back")):
        monkeypatch.setattr(dl, "repair_triangulation", fake)
        caplog.clear()
        with caplog.at_level(logging.INFO, logger="adele.tetgrid"):
            g.rebuild()
        assert g.last_rebuild_path == "full" and "repair not usable" in caplog.text and msg in caplog.text
        assert _tet_set(g.tets.numpy()) == _scipy_tets(g.points)
        assert (tet_signed_volumes6(g.points, g.tets) > 0).all()


def test_repair_from_config_and_state_dict():
    from adele.config import GridConfig

    cfg = GridConfig(n_init=300, cage_points=200, backend="warp", repair=True)
    assert GridConfig().repair is True  # the default: repair whenever the Warp Delaunay is the back end
    g = TetGrid.from_config(cfg)
    assert g.repair and g.can_repair()
    h = TetGrid.from_config(GridConfig(n_init=300, cage_points=200, backend="warp", repair=False), build=False)
    assert not h.repair
    sd = g.state_dict()
    assert set(sd) == set(h.state_dict()) and "repair" not in sd["_extra_state"]  # checkpoint format unchanged
    h.repair = True
    h.load_state_dict(sd)
    assert h.can_repair()  # loaded tets describe the loaded points: the next rebuild may repair them
    _move(h, 0.01, 7)
    h.rebuild()
    assert h.last_rebuild_path == "repair" and _tet_set(h.tets.numpy()) == _scipy_tets(h.points)


def test_repair_chains_previous_warp_result(monkeypatch, caplog, warp_repair_calls):
    from adele.delaunay import warp as dw

    seen, spy = warp_repair_calls, dw.repair  # the fixture's recording wrapper (restored after the failure case)
    g = _repair_grid(repair=True)
    lt = g.last_triangulation
    assert not lt.repaired and isinstance(lt.warp_result, dw.WarpResult)  # full warp build, kept for chaining
    for k in range(3):
        prev = g.last_triangulation.warp_result
        _move(g, 0.01, 20 + k)
        g.rebuild()
        assert g.last_rebuild_path == "repair" and g.last_triangulation.repaired
        assert seen[-1] is prev and prev.nb is not None  # chained: the previous result, adjacency and all
        assert _tet_set(g.tets.numpy()) == _scipy_tets(g.points) and g.tets.dtype == torch.int32
        # the grid holds the repaired tets in canonical form; the WarpResult keeps the back end's own order
        wp_tets = torch.from_numpy(g.last_triangulation.warp_result.tets_wp.numpy().reshape(-1, 4))
        assert torch.equal(g.tets, canonical_tets(wp_tets))
    # the real internal fallback (the warp repair fails) is detected through `repaired`
    n_calls = len(seen)

    def fails(points, prev_tets, **k):
        seen.append(prev_tets)
        raise dw.WarpDelaunayError("simulated repair failure")

    monkeypatch.setattr(dw, "repair", fails)
    _move(g, 0.01, 30)
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="adele.tetgrid"):
        g.rebuild()
    assert len(seen) == n_calls + 1 and "simulated repair failure" in caplog.text and "fell back" in caplog.text
    assert g.last_rebuild_path == "full" and not g.last_triangulation.repaired
    assert _tet_set(g.tets.numpy()) == _scipy_tets(g.points)
    # after a checkpoint load (no last result) the repair starts from the loaded tets
    monkeypatch.setattr(dw, "repair", spy)
    h = _repair_grid(repair=True, build=False)
    h.load_state_dict(g.state_dict())
    _move(h, 0.01, 31)
    h.rebuild()
    assert h.last_rebuild_path == "repair" and isinstance(seen[-1], np.ndarray)
    assert _tet_set(h.tets.numpy()) == _scipy_tets(h.points)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_repair_on_cuda_stays_on_device(monkeypatch):
    from adele.delaunay import warp as dw

    seen = []
    real = dw.repair

    def spy(points, prev_tets, **k):
        seen.append((points, prev_tets, k))
        return real(points, prev_tets, **k)

    monkeypatch.setattr(dw, "repair", spy)
    monkeypatch.setenv("ADELE_WARP_DELAUNAY_DEVICE", "cuda:0")
    g = _repair_grid(repair=True, device="cuda:0")
    for k in range(2):
        prev = g.last_triangulation.warp_result
        _move_dev = torch.randn(g.num_free, 3, generator=torch.Generator().manual_seed(40 + k)).cuda()
        with torch.no_grad():
            g.points[g.n_cage:] += 0.01 * _move_dev
        g.clamp_()
        g.rebuild()
        pts, prev_in, kw = seen[-1]
        assert g.last_rebuild_path == "repair" and g.last_triangulation.repaired
        assert pts.is_cuda and prev_in is prev and kw["download"] is False and g.last_triangulation.tets is None
        assert g.tets.is_cuda and g.tets.dtype == torch.int32
        assert _tet_set(g.tets.cpu().numpy()) == _scipy_tets(g.points.cpu())


def test_mark_visible_with_a_mask_equals_marking_the_selected_tets():
    """mark_visible(ids, mask=m) (the trainer's sync-free form: no compaction) marks exactly the corners of
    ids[m], ignoring negative and out-of-range ids, and accumulates over calls."""
    g = small_grid(1200)
    gen = torch.Generator().manual_seed(3)
    ids = torch.randint(-3, g.num_tets + 3, (500,), generator=gen)
    m = torch.rand(500, generator=gen) < 0.3
    refine.mark_visible(g, ids, mask=m)
    sel = ids[m]
    sel = sel[(sel >= 0) & (sel < g.num_tets)]
    want = torch.zeros(g.num_points, dtype=torch.bool)
    want[g.tets[sel].long().reshape(-1)] = True
    assert torch.equal(g.vertex_active, want) and want.any()
    refine.mark_visible(g, torch.tensor([0, 1]), mask=torch.tensor([False, True]))
    want[g.tets[1].long()] = True
    assert torch.equal(g.vertex_active, want)
    refine.mark_visible(g, ids, mask=torch.zeros(500, dtype=torch.bool))  # nothing selected: unchanged
    assert torch.equal(g.vertex_active, want)
    with pytest.raises(ValueError, match="mask has 3 elements"):
        refine.mark_visible(g, ids, mask=torch.ones(3, dtype=torch.bool))


# ----------------------------------------------------------------------------------------- deferred prune


def _tets_with_active_corner(points, tets, active):
    """Set of tets (as sorted corner-position tuples) with at least one active corner."""
    p = points.detach().double().numpy()
    t = tets.long()
    sel = t[active[t].any(1)].numpy()
    return {tuple(sorted(tuple(x) for x in p[row].tolist())) for row in sel}


def test_deferred_prune_keeps_the_active_tets_and_matches_an_immediate_prune():
    """prune(defer=True) only marks the vertices; the next densify removes them and inserts its points into
    tets of kept vertices in one update. The tets around the active vertices are the same as after an
    immediate prune (removal only re-triangulates the removed vertices' stars)."""
    a, b = small_grid(1500, seed=4), small_grid(1500, seed=4)
    vis = torch.arange(0, a.num_tets, 400)
    for g in (a, b):
        refine.mark_visible(g, vis)
    active = a.vertex_active.clone()
    before = _tets_with_active_corner(a.points, a.tets, active)
    ua = refine.prune(a)  # immediate: the reference
    assert ua.n_removed > 0.2 * ua.n_before
    n = b.num_points
    ub = refine.prune(b, defer=True)
    assert ub.kind == "none" and b.num_points == n and not b.needs_rebuild
    assert refine.pending_prune_count(b) == n - ua.n_after and not b.vertex_active.any()
    assert torch.equal(torch.nonzero(~b.prune_pending).squeeze(1), ua.index)  # the same vertices stay
    # the pruned grid's tets with an active corner are the ones of before the prune
    a_active = active[ua.index]
    assert _tets_with_active_corner(a.points, a.tets, a_active) == before
    # densify: one update removes the pending vertices and inserts into tets whose corners all stay
    k_cap = ua.n_after + 200
    old_tets, old_pts, pending = b.tets.long().clone(), b.points.detach().clone(), b.prune_pending.clone()
    ud = refine.densify(b, 0.5, max_points=k_cap, rebuild=False)
    assert b.num_points == k_cap and refine.pending_prune_count(b) == 0 and b.n_prune == 1 and b.needs_rebuild
    assert not pending[old_tets[ud.parent_tet]].any()
    assert torch.equal(b.points.detach()[: ua.n_after], old_pts[ua.index])  # kept rows first, in order
    assert torch.equal(b.points.detach()[: ua.n_after], a.points.detach())
    b.rebuild()
    assert torch.unique(b.tets).numel() == b.num_points and (tet_signed_volumes6(b.points, b.tets) > 0).all()


def test_deferred_prune_without_insertions_and_revived_vertices():
    g = small_grid(1200, seed=6)
    refine.mark_visible(g, torch.arange(0, g.num_tets, 400))
    refine.prune(g, defer=True)
    pend = refine.pending_prune_count(g)
    assert pend > 0.2 * g.num_points
    # a pending vertex that becomes active again before the densify stays (with its 1-ring)
    v = int(torch.nonzero(g.prune_pending)[0])
    refine.mark_visible(g, torch.nonzero((g.tets.long() == v).any(1)).squeeze(1)[:1])
    n = g.num_points
    upd = refine.densify(g, 0.5, max_points=0, rebuild=False)  # nothing to insert: the removal alone
    assert upd.kind == "prune" and refine.pending_prune_count(g) == 0
    assert g.num_points == upd.n_after and n - pend < upd.n_after < n
    # an explicit (non-deferred) prune also removes what is pending
    h = small_grid(1200, seed=6)
    refine.mark_visible(h, torch.arange(0, h.num_tets, 400))
    refine.prune(h, defer=True)
    pend = refine.pending_prune_count(h)
    upd = refine.prune(h)  # no marks since: removes the pending vertices
    assert upd.kind == "prune" and upd.n_before - upd.n_after == pend and refine.pending_prune_count(h) == 0
    # ... and keeps a pending vertex that is active again by then
    q = small_grid(1200, seed=6)
    refine.mark_visible(q, torch.arange(0, q.num_tets, 400))
    refine.prune(q, defer=True)
    v = int(torch.nonzero(q.prune_pending)[0])
    p_v = q.points.detach()[v].clone()
    refine.mark_visible(q, torch.nonzero((q.tets.long() == v).any(1)).squeeze(1)[:1])
    refine.prune(q)
    assert (q.points.detach() == p_v).all(1).any() and refine.pending_prune_count(q) == 0


def test_deferred_prune_survives_a_checkpoint_and_old_checkpoints_load():
    g = small_grid(900, seed=2)
    refine.mark_visible(g, torch.arange(0, g.num_tets, 400))
    refine.prune(g, defer=True)
    st = g.state_dict()
    h = TetGrid(50, seed=9, cage_points=40, build=False)
    h.load_state_dict(st)
    assert torch.equal(h.prune_pending, g.prune_pending) and refine.pending_prune_count(h) > 0
    old = {k: v for k, v in st.items() if k != "prune_pending"}  # a checkpoint from before this buffer
    h2 = TetGrid(50, seed=9, cage_points=40, build=False)
    h2.load_state_dict(old)
    assert h2.prune_pending.shape == (g.num_points,) and refine.pending_prune_count(h2) == 0


def test_canonical_tets_is_order_free_and_keeps_orientation():
    from scipy.spatial import Delaunay

    rng = np.random.default_rng(3)
    pts = torch.from_numpy(rng.uniform(-1, 1, (300, 3)))
    tets, _, _ = dl.orient_tets(pts.numpy(), Delaunay(pts.numpy()).simplices.astype(np.int32))
    tets = torch.from_numpy(tets)
    c = canonical_tets(tets)
    assert c.dtype == tets.dtype and c.shape == tets.shape
    assert _tet_set(c.numpy()) == _tet_set(tets.numpy())
    assert (tet_signed_volumes6(pts, c) > 0).all()  # orientation kept
    # ids ascending up to the last two; rows in lexicographic order
    assert (c[:, 0] < c[:, 1]).all() and (c[:, 1] < c[:, 2]).all() and (c[:, 1] < c[:, 3]).all()
    key = [tuple(r) for r in c.tolist()]
    assert key == sorted(key)
    # the same tets listed in another order, each written with another even permutation of its corners:
    # the same tensor
    evens = [(0, 1, 2, 3), (1, 2, 0, 3), (2, 0, 1, 3), (1, 0, 3, 2), (3, 2, 1, 0), (0, 2, 3, 1), (0, 3, 1, 2),
             (2, 3, 0, 1), (3, 1, 0, 2), (1, 3, 2, 0), (2, 1, 3, 0), (3, 0, 2, 1)]
    pick = torch.from_numpy(rng.integers(0, len(evens), len(tets)))
    perm = torch.tensor(evens)[pick]
    shuffled = torch.gather(tets, 1, perm)[torch.from_numpy(rng.permutation(len(tets)))]
    assert (tet_signed_volumes6(pts, shuffled) > 0).all()
    assert torch.equal(canonical_tets(shuffled), c)
    assert torch.equal(canonical_tets(c.long()), c.long())
    # an odd permutation flips the orientation, and so does its canonical form
    flipped = tets[:, [1, 0, 2, 3]]
    assert (tet_signed_volumes6(pts, canonical_tets(flipped)) < 0).all()
    with pytest.raises(ValueError, match="shape"):
        canonical_tets(tets[:, :3])



@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_canonical_tets_cuda_matches_cpu():
    from scipy.spatial import Delaunay

    pts = np.random.default_rng(4).uniform(-1, 1, (2000, 3))
    tets = torch.from_numpy(Delaunay(pts).simplices.astype(np.int32))
    tets = tets[torch.randperm(len(tets), generator=torch.Generator().manual_seed(0))]
    assert torch.equal(canonical_tets(tets.cuda()).cpu(), canonical_tets(tets))

def test_scipy_and_warp_grids_install_the_same_tets():
    """The same points rebuilt by scipy (full builds) and by the Warp back end (full build, then repairs of
    its previous tets) give the same tets tensor: canonical form, the Delaunay tets being unique."""
    gs = [_repair_grid(backend="scipy"), _repair_grid(backend="warp", repair=True)]
    assert torch.equal(gs[0].points, gs[1].points)
    assert torch.equal(gs[0].tets, gs[1].tets)
    for k in range(3):
        for g in gs:
            _move(g, 0.01, 10 + k)
            g.rebuild()
        assert gs[1].last_rebuild_path == "repair"
        assert torch.equal(gs[0].tets, gs[1].tets)
