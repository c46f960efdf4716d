"""The DTU surface evaluation protocol (as used by NeuS / 2DGS / PGSR / ADELE), for users who have the
official DTU ground-truth files.

Needed files under ``dtu_gt_dir`` (the "SampleSet/MVS Data" download of DTU)::

    ObsMask/ObsMask{scan}_10.mat   (ObsMask [X,Y,Z] bool, BB [2,3], Res scalar; millimetres)
    ObsMask/Plane{scan}.mat        (P [4] ground-plane coefficients)
    Points/stl/stl{scan:03d}_total.ply   (GT structured-light point cloud)

Protocol, all in DTU world coordinates (mm). A mesh in adele's normalised coordinates is first mapped
to DTU world space with the dataset's ``scale_mat`` (``X_world = scale_mat @ [X, 1]``, see
docs/conventions.md, scene normalisation):

1. sample the mesh at density 0.2 mm (every vertex + a regular barycentric lattice per triangle whose
   spacing is 0.2 mm measured perpendicular to the edges),
2. greedy radius downsample to 0.2 mm (random order),
3. keep points inside the bounding box ``BB`` (padded by 60 mm below, 120 mm above) and inside the
   observation mask ``ObsMask`` (voxel size ``Res``),
4. accuracy = mean distance data -> stl over distances < 20 mm; completeness = mean distance of stl points
   above the ground plane -> data points inside the box (not mask-filtered), over distances < 20 mm;
   overall = (accuracy + completeness) / 2.
"""

from __future__ import annotations

import math
import os
from typing import Optional

import numpy as np

from .metrics import nn_distance


def lattice_sample_mesh(verts: np.ndarray, faces: np.ndarray, density: float = 0.2) -> np.ndarray:
    """Mesh vertices plus a regular barycentric lattice on every triangle with spacing ``density``.

    For a triangle (p0, p1, p2) with edges e1 = p1 - p0, e2 = p2 - p0 the lattice step along e_k is
    ``density * sqrt(|e1||e2| / |e1 x e2|)``; lattice points (i + 1/2) / n1, (j + 1/2) / n2 with
    a + b < 1 are kept. Returns [P,3] float64."""
    v = np.asarray(verts, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    out = [v]
    if len(f):
        tv = v[f]
        e1 = tv[:, 1] - tv[:, 0]
        e2 = tv[:, 2] - tv[:, 0]
        l1 = np.linalg.norm(e1, axis=1)
        l2 = np.linalg.norm(e2, axis=1)
        a2 = np.linalg.norm(np.cross(e1, e2), axis=1)
        ok = a2 > 0
        e1, e2, tv, l1, l2, a2 = e1[ok], e2[ok], tv[ok], l1[ok], l2[ok], a2[ok]
        thr = density * np.sqrt(l1 * l2 / a2)
        n1 = np.floor(l1 / thr).astype(np.int64)
        n2 = np.floor(l2 / thr).astype(np.int64)
        # group triangles by lattice size so the work is vectorised per (n1, n2)
        keys = n1 * (n2.max(initial=0) + 1) + n2
        order = np.argsort(keys, kind="stable")
        uniq, starts = np.unique(keys[order], return_index=True)
        bounds = list(starts) + [len(order)]
        for gi in range(len(uniq)):
            idx = order[bounds[gi]:bounds[gi + 1]]
            a_n, b_n = int(n1[idx[0]]), int(n2[idx[0]])
            ga, gb = np.meshgrid(np.arange(a_n + 1) + 0.5, np.arange(b_n + 1) + 0.5, indexing="ij")
            ca = ga.ravel() / max(a_n, 1e-7)
            cb = gb.ravel() / max(b_n, 1e-7)
            keep = ca + cb < 1
            ca, cb = ca[keep], cb[keep]
            if len(ca) == 0:
                continue
            pts = (tv[idx, 0][:, None, :] + e1[idx][:, None, :] * ca[None, :, None]
                   + e2[idx][:, None, :] * cb[None, :, None])
            out.append(pts.reshape(-1, 3))
    return np.concatenate(out, 0)


def radius_downsample(points: np.ndarray, radius: float, seed: int = 0) -> np.ndarray:
    """Greedy Poisson-disk style thinning: visit points in a random order, keep a point unless an
    already kept point lies within ``radius``. Returns the kept points [Q,3]."""
    from scipy.spatial import cKDTree

    pts = np.asarray(points, dtype=np.float64)
    if len(pts) == 0:
        return pts
    rng = np.random.default_rng(seed)
    pts = pts[rng.permutation(len(pts))]
    tree = cKDTree(pts)
    neigh = tree.query_ball_point(pts, r=radius)
    keep = np.ones(len(pts), dtype=bool)
    for i, nb in enumerate(neigh):
        if keep[i]:
            keep[nb] = False
            keep[i] = True
    return pts[keep]


def _load_mat(path: str) -> dict:
    from scipy.io import loadmat

    if not os.path.isfile(path):
        raise FileNotFoundError(f"DTU ground-truth file missing: {path}")
    return loadmat(path)


def gt_files(dtu_gt_dir: str, scan: int) -> tuple[str, str, str]:
    """The observation mask, ground plane and GT point cloud files of ``scan`` (module docstring)."""
    return (os.path.join(dtu_gt_dir, "ObsMask", f"ObsMask{scan}_10.mat"),
            os.path.join(dtu_gt_dir, "ObsMask", f"Plane{scan}.mat"),
            os.path.join(dtu_gt_dir, "Points", "stl", f"stl{scan:03d}_total.ply"))


def load_dtu_gt(dtu_gt_dir: str, scan: int):
    """Load (obs_mask [X,Y,Z] bool, bb [2,3], res float, plane [4], stl [P,3]) for ``scan``."""
    import trimesh

    mask_path, plane_path, stl_path = gt_files(dtu_gt_dir, scan)
    m = _load_mat(mask_path)
    obs, bb, res = m["ObsMask"].astype(bool), m["BB"].astype(np.float64), float(np.asarray(m["Res"]).ravel()[0])
    plane = _load_mat(plane_path)["P"].astype(np.float64).ravel()
    if not os.path.isfile(stl_path):
        raise FileNotFoundError(f"DTU ground-truth file missing: {stl_path}")
    stl = np.asarray(trimesh.load(stl_path, process=False).vertices, dtype=np.float64)
    return obs, bb, res, plane, stl


def dtu_evaluate_points(data_pcd: np.ndarray, obs_mask: np.ndarray, bb: np.ndarray, res: float,
                        plane: np.ndarray, stl: np.ndarray, density: float = 0.2, max_dist: float = 20.0,
                        patch: float = 60.0, seed: int = 0) -> dict:
    """Steps 2-4 of the protocol on an already-sampled point cloud ``data_pcd`` [P,3] (DTU mm)."""
    data_down = radius_downsample(data_pcd, density, seed=seed)
    bb = np.asarray(bb, dtype=np.float64).reshape(2, 3)
    inbound = np.all((data_down >= bb[:1] - patch) & (data_down < bb[1:] + patch * 2), axis=-1)
    data_in = data_down[inbound]
    grid = np.around((data_in - bb[:1]) / res).astype(np.int64)
    shape = np.asarray(obs_mask.shape)[None]
    grid_in = np.all((grid >= 0) & (grid < shape), axis=-1)
    g = grid[grid_in]
    in_obs = obs_mask[g[:, 0], g[:, 1], g[:, 2]].astype(bool)
    data_in_obs = data_in[grid_in][in_obs]

    d2s = nn_distance(data_in_obs, stl)
    stl_h = np.concatenate([stl, np.ones_like(stl[:, :1])], -1)
    above = (stl_h @ np.asarray(plane, dtype=np.float64).reshape(4)) > 0
    s2d = nn_distance(stl[above], data_in)

    def trimmed_mean(d):
        d = d[d < max_dist]
        return float(d.mean()) if len(d) else math.inf

    acc, comp = trimmed_mean(d2s), trimmed_mean(s2d)
    return {
        "accuracy": acc,
        "completeness": comp,
        "chamfer": 0.5 * (acc + comp),
        "num_data_points": int(len(data_down)),
        "num_data_in_obs": int(len(data_in_obs)),
        "num_stl_above": int(above.sum()),
    }


def dtu_evaluate_mesh(verts: np.ndarray, faces: np.ndarray, scan: int, dtu_gt_dir: str,
                      scale_mat: Optional[np.ndarray] = None, density: float = 0.2, max_dist: float = 20.0,
                      seed: int = 0) -> dict:
    """Full DTU protocol for a mesh (``verts`` [V,3] in adele's normalised coordinates if ``scale_mat``
    [4,4] is given, else already in DTU world mm). Returns accuracy / completeness / chamfer in mm."""
    v = np.asarray(verts, dtype=np.float64)
    if scale_mat is not None:
        S = np.asarray(scale_mat, dtype=np.float64)
        v = v @ S[:3, :3].T + S[:3, 3]
    obs, bb, res, plane, stl = load_dtu_gt(dtu_gt_dir, scan)
    pcd = lattice_sample_mesh(v, faces, density)
    out = dtu_evaluate_points(pcd, obs, bb, res, plane, stl, density=density, max_dist=max_dist, seed=seed)
    out["scan"] = int(scan)
    return out
