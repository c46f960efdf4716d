"""Mesh-quality report and visibility-based triangle filtering.

- :func:`mesh_report`: watertight (every undirected edge in exactly two faces, opposite directions),
  edge/vertex manifoldness, triangle / vertex counts, connected components, Euler characteristic,
  interior-angle histogram (degrees) and degenerate-face count.
- :func:`triangle_view_counts`: in how many views every triangle is visible, from the rasterizer's
  triangle ids (``rast[..., 3] = id + 1``, docs/conventions.md) at ``scale`` x the view resolution.
- :func:`visibility_filter` (ADELE App. C): render every training view at 2x resolution, a triangle is
  *observed* when seen in more than one view; remove every vertex whose incident triangles are all
  unobserved (with the faces using it).
- :func:`cull_unseen` (Stanford-ORB style): drop triangles seen in no view.

Mesh arrays: ``verts`` [V,3] float, ``faces`` [F,3] int (numpy or torch).
"""

from __future__ import annotations

import numpy as np
import torch


def _np_mesh(verts, faces):
    v = verts.detach().cpu().numpy() if isinstance(verts, torch.Tensor) else np.asarray(verts)
    f = faces.detach().cpu().numpy() if isinstance(faces, torch.Tensor) else np.asarray(faces)
    return v.astype(np.float64), f.astype(np.int64).reshape(-1, 3)


def _angle_stats(v: torch.Tensor, f: torch.Tensor, angle_bins: int) -> dict:
    """The angle and area fields of :func:`mesh_report` from float64 ``v`` [V,3] and int64 ``f`` [F,3]
    (F > 0) on any device (both report paths): interior angles in degrees (corner k's sides are e[k], to the next corner, and
    -e[k - 1], to the previous one), degenerate faces (twice the area <= 1e-14), and the angle histogram
    binned as np.histogram does (bin from the scaled value, then corrected against the edges) with a
    bincount (torch.histc has no deterministic CUDA kernel)."""
    p = v[f]
    e = [p[:, (k + 1) % 3] - p[:, k] for k in range(3)]
    ln = [x.norm(dim=1) for x in e]
    ang = torch.empty((f.shape[0], 3), dtype=torch.float64, device=f.device)
    for k in range(3):
        den = ln[k] * ln[k - 1]
        dot = -(e[k] * e[k - 1]).sum(1)
        cos = torch.where(den > 0, dot / den.clamp_min(1e-300), torch.ones_like(den))
        ang[:, k] = torch.rad2deg(torch.arccos(cos.clamp(-1.0, 1.0)))
    area2 = torch.linalg.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]).norm(dim=1)
    edges = np.histogram_bin_edges(np.zeros(1), bins=angle_bins, range=(0.0, 180.0))
    x = ang.reshape(-1)
    e_t = torch.as_tensor(edges, dtype=torch.float64, device=f.device)
    idx = (x * (angle_bins / 180.0)).floor().long().clamp_(0, angle_bins - 1)
    idx -= (x < e_t[idx]).long()
    idx += ((x >= e_t[idx + 1]) & (idx != angle_bins - 1)).long()
    hist = torch.bincount(idx, minlength=angle_bins)
    return {
        "degenerate_faces": int((area2 <= 1e-14).sum()),
        "min_angle_deg": float(ang.min()), "max_angle_deg": float(ang.max()),
        "mean_abs_dev_from_60_deg": float((ang - 60.0).abs().mean()),
        "angle_hist_deg": {"edges": [float(x) for x in edges], "counts": [int(c) for c in hist.tolist()]},
    }


def _components(n_nodes: int, a: np.ndarray, b: np.ndarray):
    """(number of components, component label [n_nodes]) of the undirected graph with edges a[k] - b[k]."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    g = coo_matrix((np.ones(len(a)), (a, b)), shape=(n_nodes, n_nodes))
    return connected_components(g, directed=False)


def _face_components(nv: int, f: np.ndarray, used) -> int:
    """Connected components of the faces ``f`` [F,3] through shared vertices, counted over the ``used``
    vertices (indices or a mask over the ``nv`` vertices)."""
    fc = _components(nv, np.concatenate([f[:, 0], f[:, 1]]), np.concatenate([f[:, 1], f[:, 2]]))[1]
    return int(len(np.unique(fc[used])))


def _edge_table(f: torch.Tensor):
    """(undirected edge keys [E,2] in lexicographic order, use count [E], directed-duplicate flag [E], edge
    of each face side [3F], face sides grouped by edge [3F]) of an int64 face tensor [F,3] on any device;
    face side j of face i (vertices f[i, j] -> f[i, (j + 1) % 3]) is entry j * F + i, and the sides of
    edge e are ``order[start_e:start_e + count_e]``."""
    dev = f.device
    d = torch.cat([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], 0)
    u = d.sort(1).values
    # rows (lo, hi) as one int64 key lo * n + hi, sorted once
    n = int(f.max()) + 1 if f.numel() else 1
    ks, order = torch.sort(u[:, 0] * n + u[:, 1])
    new = torch.ones(ks.shape[0], dtype=torch.bool, device=dev)
    new[1:] = ks[1:] != ks[:-1]
    starts = new.nonzero().squeeze(1)
    counts = torch.diff(starts, append=torch.tensor([ks.shape[0]], device=dev))
    inv = torch.empty_like(order)
    inv[order] = torch.cumsum(new, 0) - 1
    ukeys = ks[starts]
    keys = torch.stack([torch.div(ukeys, n, rounding_mode="floor"), ukeys % n], 1)
    # directed uses: an edge used twice must be used once in each direction
    nfwd = torch.bincount(inv[d[:, 0] < d[:, 1]], minlength=counts.shape[0])
    bad_dir = (counts == 2) & (nfwd != 1)
    return keys, counts, bad_dir, inv, order


def edge_stats(faces):
    """(undirected edge keys [E,2], use count [E], directed-duplicate flag [E]) of a face array."""
    _, f = _np_mesh(np.zeros((0, 3)), faces)
    return tuple(x.numpy() for x in _edge_table(torch.from_numpy(f))[:3])


def mesh_report(verts, faces, angle_bins: int = 18) -> dict:
    """Quality report of a triangle mesh (JSON-serialisable dict), ``verts`` / ``faces`` numpy arrays or
    torch tensors. A closed, consistently oriented mesh (the marching-tets case) is reported where its
    tensors are (:func:`_closed_report`: torch, on a GPU when they are there; numpy input on the CPU);
    any other mesh, and an empty one, by :func:`_general_report` (numpy)."""
    if isinstance(verts, torch.Tensor) and isinstance(faces, torch.Tensor):
        vt, ft = verts.detach(), faces.detach().to(torch.int64).reshape(-1, 3)
    else:
        v, f = _np_mesh(verts, faces)
        vt, ft = torch.from_numpy(v), torch.from_numpy(f)
    if not ft.numel():
        return _general_report(verts, faces, angle_bins)
    table = _edge_table(ft)  # shared by both paths: the closed one returns None early from it
    rep = _closed_report(vt, ft, angle_bins, table)
    return rep if rep is not None else _general_report(verts, faces, angle_bins, table)


def _general_report(verts, faces, angle_bins: int = 18, table=None) -> dict:
    """:func:`mesh_report` of any mesh, on the host: the fans of every vertex by a component search (scipy).
    ``table``: the faces' :func:`_edge_table` when the caller has it (on any device)."""
    v, f = _np_mesh(verts, faces)
    rep = {"num_vertices": int(len(v)), "num_faces": int(len(f))}
    if len(f) == 0:
        rep.update(watertight=False, edge_manifold=False, vertex_manifold=False, consistently_oriented=False,
                   num_components=0, euler_characteristic=int(len(v)), boundary_edges=0,
                   nonmanifold_edges=0, degenerate_faces=0, angle_hist_deg={"edges": [], "counts": []})
        return rep
    vt, ft = torch.from_numpy(v), torch.from_numpy(f)
    keys, counts, bad_dir, side_edge = (x.cpu().numpy() for x in (table or _edge_table(ft))[:4])
    boundary = int((counts == 1).sum())
    nonman = int((counts > 2).sum())
    edge_manifold = nonman == 0
    oriented = bool(edge_manifold and not bad_dir.any())
    # vertex manifoldness: the link of every used vertex must be one connected fan. A fan node is a (vertex,
    # incident edge) pair, numbered 2 e + (the vertex is edge e's higher end); the corner of face i at vertex
    # f[i, j] joins its two edges' nodes: side j (to the next vertex) and side j - 1 (from the previous one)
    nv, nf = len(v), len(f)
    corner_v = f.T.reshape(-1)  # corner j * F + i = f[i, j]
    e_next = side_edge
    e_prev = side_edge.reshape(3, nf)[[2, 0, 1]].reshape(-1)
    node_a = 2 * e_next + (corner_v == keys[e_next, 1])
    node_b = 2 * e_prev + (corner_v == keys[e_prev, 1])
    n_comp, comp = _components(2 * len(keys), node_a, node_b)
    owner = keys.reshape(-1)  # node 2 e + s belongs to keys[e, s]
    # every edge's two ends are used vertices, so each fan has nodes, and all of them have one owner
    comp_owner = np.empty(n_comp, np.int64)
    comp_owner[comp] = owner
    fans = np.bincount(comp_owner, minlength=nv)
    used_v = np.flatnonzero(np.bincount(corner_v, minlength=nv))  # = np.unique(corner_v)
    vertex_manifold = bool(edge_manifold and (fans[used_v] == 1).all())
    ncomp = _face_components(nv, f, used_v)
    used = len(used_v)
    rep.update(
        watertight=bool(boundary == 0 and oriented),
        edge_manifold=bool(edge_manifold),
        vertex_manifold=vertex_manifold,
        consistently_oriented=oriented,
        boundary_edges=boundary,
        nonmanifold_edges=nonman,
        num_components=ncomp,
        num_used_vertices=int(used),
        euler_characteristic=int(used - len(keys) + len(f)),
        **_angle_stats(vt, ft, angle_bins),
    )
    return rep


@torch.no_grad()
def _closed_report(verts: torch.Tensor, faces: torch.Tensor, angle_bins: int = 18, table=None) -> dict | None:
    """:func:`mesh_report` of a closed, consistently oriented mesh in torch tensors (``verts`` [V,3]
    float, ``faces`` [F,3] int, F > 0, on any device), computed where they are (only the connected
    components on the host, scipy); None for any other mesh. The corners around a vertex of such a mesh
    form cycles: corner (i, j) at w has the outgoing side w -> u, whose twin u -> w is side j' of face i',
    whose corner at w is (i', j' + 1). Each cycle is one fan, labelled with its smallest corner by pointer
    doubling (cycles are as long as vertex degrees: a few doublings), so no graph search is needed. For the
    1.7M faces of a DTU mesh: 0.61 s on an H200 against 3.6 s for :func:`_general_report` on its host
    (``benchmarks/bench_mesh_report.py``). The same fields and values as :func:`_general_report`; the
    angle figures agree to float64 rounding. ``table``: the faces' :func:`_edge_table` when the caller has it."""
    dev = faces.device
    v = verts.detach().to(torch.float64)
    f = faces.detach().to(torch.int64).reshape(-1, 3)
    nv, nf = v.shape[0], f.shape[0]
    _, counts, bad_dir, _, order = table or _edge_table(f)
    if bool(((counts != 2) | bad_dir).any()):  # a boundary or non-manifold edge, or faces flipped
        return None
    n_edges = int(counts.shape[0])
    # fans: cycles of corners
    pairs = order.reshape(-1, 2)
    twin = torch.empty_like(order)
    twin[pairs[:, 0]] = pairs[:, 1]
    twin[pairs[:, 1]] = pairs[:, 0]
    nxt = (torch.div(twin, nf, rounding_mode="floor") + 1) % 3 * nf + twin % nf
    corner_v = f.T.reshape(-1)
    deg = torch.bincount(corner_v, minlength=nv)
    ar = torch.arange(3 * nf, device=dev)
    lab = ar.clone()
    span, max_deg = 1, int(deg.max())
    while span < max_deg:
        lab = torch.minimum(lab, lab[nxt])
        nxt = nxt[nxt]
        span *= 2
    fans = torch.bincount(corner_v[lab == ar], minlength=nv)
    used = deg > 0
    vertex_manifold = bool((fans[used] == 1).all())
    n_used = int(used.sum())
    ncomp = _face_components(nv, f.cpu().numpy(), used.cpu().numpy())  # on the host (scipy)
    return {
        "num_vertices": int(nv), "num_faces": int(nf),
        "watertight": True, "edge_manifold": True, "vertex_manifold": vertex_manifold,
        "consistently_oriented": True, "boundary_edges": 0, "nonmanifold_edges": 0,
        "num_components": ncomp, "num_used_vertices": n_used,
        "euler_characteristic": int(n_used - n_edges + nf),
        **_angle_stats(v, f, angle_bins),
    }


# --------------------------------------------------------------------------------- visibility


@torch.no_grad()
def triangle_view_counts(verts, faces, cameras, scale: float = 2.0, device="cpu", batch: int = 1) -> np.ndarray:
    """Number of views [F] (int64) in which each triangle covers at least one pixel centre.

    ``cameras``: :class:`adele.cameras.Cameras`; rendered at ``scale`` x their resolution with the
    adele rasterizer (``adele.ops.rasterize``)."""
    from adele.ops.rasterize import rasterize

    dev = torch.device(device)
    v = torch.as_tensor(np.asarray(_np_mesh(verts, faces)[0]), dtype=torch.float32, device=dev)
    f = torch.as_tensor(_np_mesh(verts, faces)[1], dtype=torch.int32, device=dev).contiguous()
    F = f.shape[0]
    counts = torch.zeros(F, dtype=torch.int64, device=dev)
    if F == 0:
        return counts.cpu().numpy()
    cams = cameras.scaled(scale) if scale != 1.0 else cameras
    cams = cams.to(dev)
    for s in range(0, len(cams), batch):
        sub = cams[list(range(s, min(s + batch, len(cams))))]
        pos = sub.world_to_clip(v)
        rast, _ = rasterize(None, pos, f, (sub.height, sub.width))
        ids = torch.floor(rast[..., 3] + 0.5).long()  # id + 1 (an exact integer in float32), 0 = empty
        for b in range(ids.shape[0]):
            seen = torch.unique(ids[b])
            seen = seen[seen > 0] - 1
            counts[seen] += 1
    return counts.cpu().numpy()


def remove_faces(verts, faces, keep_face: np.ndarray):
    """Keep faces where ``keep_face`` [F] is True and drop unreferenced vertices; returns (v, f)."""
    v, f = _np_mesh(verts, faces)
    f = f[np.asarray(keep_face, dtype=bool)]
    used = np.unique(f.reshape(-1))
    remap = np.full(len(v), -1, np.int64)
    remap[used] = np.arange(len(used))
    return v[used], remap[f]


def drop_small_components(verts, faces, min_faces: int):
    """Remove the connected components (faces sharing vertices) with fewer than ``min_faces`` faces,
    e.g. floaters; whole components go, so a watertight mesh stays watertight. Returns (v, f, n_removed)."""
    v, f = _np_mesh(verts, faces)
    if min_faces <= 1 or len(f) == 0:
        return v, f, 0
    a = np.concatenate([f[:, 0], f[:, 1]])
    b = np.concatenate([f[:, 1], f[:, 2]])
    comp = _components(len(v), a, b)[1][f[:, 0]]  # component of each face
    sizes = np.bincount(comp)
    keep = sizes[comp] >= int(min_faces)
    n_removed = int((sizes >= 1).sum() - np.unique(comp[keep]).size)
    v2, f2 = remove_faces(v, f, keep)
    return v2, f2, n_removed


def visibility_filter(verts, faces, view_counts: np.ndarray, min_views: int = 2):
    """App. C: triangles seen in < ``min_views`` views are unobserved; delete vertices whose incident
    triangles are all unobserved (and every face touching them). Returns (verts, faces)."""
    v, f = _np_mesh(verts, faces)
    observed = np.asarray(view_counts) >= min_views
    vert_obs = np.zeros(len(v), bool)
    vert_obs[f[observed].reshape(-1)] = True
    keep = vert_obs[f].all(1)
    return remove_faces(v, f, keep)


def cull_unseen(verts, faces, view_counts: np.ndarray):
    """Stanford-ORB culling: remove triangles seen in no view. Returns (verts, faces)."""
    return remove_faces(verts, faces, np.asarray(view_counts) > 0)
