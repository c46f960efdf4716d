"""The mesh branch of the renderer, shared by the trainer and the evaluation (ADELE §3.3-3.4, App. A).

Given a triangle mesh (marching-tets output), cameras and a shading function it renders, per view:

1. clip coordinates of all mesh vertices for all views (``Cameras.world_to_clip``),
2. rasterization (``adele.ops.rasterize``), one layer, pixel centres (docs/conventions.md),
3. interpolation of world position and area-weighted vertex normals (``adele.ops.interpolate``),
4. depth-offset sampling: N points per covered pixel around the surface along the pixel ray, with
   weights T_{i+1} - T_i (``adele.ops.offset_sampling``); N = 1 puts the single sample on the
   surface,
5. shading of every sample by ``shade_fn(x, view_dir, normal)`` (or ``shade_fn(x, view_dir, normal,
   appearance)`` with per-view appearance embeddings) and blending C = sum_i w_i c_i,
6. compositing over the background -- a constant colour, one per view, or (large scenes) a function of
   the pixel ray direction evaluated at the uncovered pixels (the environment model) -- and
   antialiasing colour + coverage together (``adele.ops.antialias``), which gives the silhouette
   gradients of the mask loss.

Everything stays on the device of the mesh; the only host syncs are the ones inside the kernels
(variable-size outputs) and the read of the number of covered pixels. That read waits for an event behind
the rasterization only: :func:`rasterize_views` (steps 1-3) queues it, :func:`shade_views` (4-6) reads it,
so a caller can queue other work in between (the trainer rasterizes its next pass of micro-batches there) and the
device stays busy while the host waits; :func:`render_mesh` is the two in a row.

:func:`render_vertex_colors` draws a mesh with fixed per-vertex colours instead (the extracted-mesh /
diffuse-albedo protocol of the evaluation).
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import Callable, Optional

import torch
from torch.utils import checkpoint as tuc

from adele.cameras import Cameras, pixel_centers
from adele.device import PendingInt
from adele.ops.antialias import antialias as aa_op
from adele.ops.interpolate import interpolate
from adele.ops.offset_sampling import offset_sample
from adele.ops.rasterize import rasterize

ShadeFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]


class EmptyMeshError(RuntimeError):
    """Marching tets produced no triangles (the SDF is positive -- or negative -- everywhere)."""


def _nullctx(_name):
    return contextlib.nullcontext()


def face_normals(verts: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Unnormalised face normals cross(v1 - v0, v2 - v0) [F,3] (length = 2 * area; outward for MT
    meshes, docs/conventions.md).

    Gathers use ``index_select`` (backward: ``index_add``, serial and deterministic on CPU) rather than
    advanced indexing, whose backward ``index_put_(accumulate=True)`` sums in a thread-dependent order
    on CPU."""
    f = faces.long()
    v0, v1, v2 = (torch.index_select(verts, 0, f[:, k]) for k in range(3))
    return torch.linalg.cross(v1 - v0, v2 - v0)


def vertex_normals(verts: torch.Tensor, faces: torch.Tensor, rel_eps: float = 1e-2) -> torch.Tensor:
    """Area-weighted unit vertex normals [K,3] (differentiable; isolated vertices get zero).

    Normalised as ``n / sqrt(|n|^2 + eps^2)`` with ``eps = rel_eps * mean |n|``: a vertex whose
    incident (marching-tets sliver) faces are nearly degenerate or cancel gets a shorter normal
    instead of a gradient that grows like ``1 / |n|`` (such spikes of 1e6 x the usual gradient were
    seen to wreck training); ordinary vertices (``|n| >> eps``) are unaffected."""
    fn = face_normals(verts, faces)
    f = faces.long()
    vn = torch.zeros_like(verts)
    for k in range(3):
        vn = vn.index_add(0, f[:, k], fn)
    n2 = (vn * vn).sum(-1, keepdim=True)
    eps = rel_eps * n2.detach().sqrt().mean().clamp_min(1e-30)
    return vn * torch.rsqrt(n2 + eps * eps)


def visible_faces(tri_ids: torch.Tensor, num_faces: int) -> torch.Tensor:
    """bool [num_faces]: the faces that cover at least one pixel, from the rasterizer's per-pixel
    triangle id + 1 (``rast[..., 3]``, 0 = background; any shape). One scatter, no sort and no host
    sync (all writes store True, so duplicates are deterministic)."""
    hit = torch.zeros(num_faces + 1, dtype=torch.bool, device=tri_ids.device)
    # index_fill_ takes the value as a kernel argument; ``hit[ids] = True`` copies a host scalar to the device
    # and waits for it
    hit.index_fill_(0, tri_ids.reshape(-1).long(), True)
    return hit[1:]


_PIXELS_H: dict = {}  # (H, W, device) -> [1, H*W, 3] homogeneous pixel centres (u, v, 1)


def _homogeneous_pixels(height: int, width: int, device) -> torch.Tensor:
    key = (int(height), int(width), str(device))
    t = _PIXELS_H.get(key)
    if t is None:
        uv = pixel_centers(height, width, device=device)  # [H,W,2]
        t = torch.cat([uv, torch.ones_like(uv[..., :1])], -1).reshape(1, height * width, 3)
        if len(_PIXELS_H) >= 8:
            _PIXELS_H.clear()
        _PIXELS_H[key] = t
    return t


def pixel_ray_dirs(cams: Cameras) -> torch.Tensor:
    """Unit world ray directions of every pixel centre [B,H,W,3] (docs/conventions.md): ``normalise(R K^-1 (u,
    v, 1))``, one batched matmul with the cameras' ``R K^-1`` (:meth:`Cameras.pixel_to_direction`) over the
    pixel grid, which is built once per image size and device."""
    B, H, W = len(cams), cams.height, cams.width
    uv1 = _homogeneous_pixels(H, W, cams.c2w.device)
    d = torch.bmm(uv1.expand(B, -1, -1), cams.pixel_to_direction().transpose(1, 2))  # [B,H*W,3]
    return (d / d.norm(dim=-1, keepdim=True)).reshape(B, H, W, 3)


def render_mesh(
    verts: torch.Tensor,
    faces: torch.Tensor,
    cams: Cameras,
    shade_fn: ShadeFn,
    *,
    background: torch.Tensor,
    n_samples: int = 1,
    sigma: Optional[torch.Tensor] = None,
    antialias: bool = True,
    generator: Optional[torch.Generator] = None,
    timers=None,
    shade_chunk: int = 0,
    appearance: Optional[torch.Tensor] = None,
    shade_pixels: bool = False,
    shade_checkpoint: bool = False,
    shade_budget: int = 0,
    cull_backfaces: bool = False,
    vertex_attr: Optional[torch.Tensor] = None,
    depth_normal: bool = True,
) -> dict:
    """Render a mesh into every camera of ``cams``.

    Args:
        verts: [K,3] float32 world-space mesh vertices (differentiable).
        faces: [F,3] int32 faces, wound outward (docs/conventions.md).
        cams: B cameras on the mesh's device, all H x W.
        shade_fn: ``(x [P,3], view_dir [P,3] unit camera->point, normal [P,3] unit) -> rgb [P,3]``; with
            ``appearance`` it gets a fourth argument, the embedding of each point's view [P,E].
        background: [3] colour composited behind the mesh, [B,3] one per view, or a callable
            ``(dirs [M,3] unit world ray directions) -> rgb [M,3]`` evaluated at the uncovered pixels
            (differentiable: it receives gradients through the composite and the antialias).
        n_samples: depth-offset samples per pixel (1 = the surface point itself).
        sigma: learnable sharpness of the offset-sampling opacity (scalar tensor), needed if n_samples > 1.
        antialias: apply the silhouette antialias to colour and coverage.
        generator: torch generator for the stratified offsets (None: global RNG).
        timers: :class:`adele.train.timers.StageTimers` or None.
        shade_chunk: evaluate ``shade_fn`` in chunks of this many points (0 = all at once).
        appearance: optional [B,E] per-view appearance embeddings (or [1,E] for all views).
        shade_pixels: ``shade_fn`` takes the samples grouped by pixel instead: ``(x [P,N,3], view_dir [P,3],
            normal [P,3][, appearance [P,E]]) -> rgb [P,N,3]`` (the N samples of a pixel share its view
            direction, normal and embedding, so a shader can encode those once per pixel:
            ``Fields.shade_pixels``); ``shade_chunk`` then counts pixels x N.
        shade_checkpoint: when gradients are on, run ``shade_fn`` in chunks of ``shade_chunk`` samples
            (default 2^20) under ``torch.utils.checkpoint``: a chunk's activations are recomputed in the
            backward pass instead of stored, so at most one chunk's live at a time (``shade_fn`` must be
            deterministic, as the fields' shading is).
        shade_budget: when gradients are on and the P x N samples exceed this many (0 = no limit), only
            the first ``shade_budget`` samples' shading activations are stored; the rest are shaded as with
            ``shade_checkpoint`` (recomputed in the backward pass, one chunk live at a time). This bounds
            the shading memory of steps that cover unusually many pixels (the initial sphere fills most
            of a close camera's view) at the price of recomputing only their excess. Same values either way.
        cull_backfaces: skip back-facing triangles in the rasterizer (``rasterize(..., cull=1)``: faces wound
            outward, docs/conventions.md). For a closed mesh seen from outside -- marching tets' meshes, with
            the cameras in free space -- back faces never win the depth test, so the image is unchanged up to
            exact depth ties at silhouettes, and the rasterizer skips ~half of the triangles' work.
        vertex_attr: optional [K,6] ``cat([verts, vertex_normals(verts, faces)], -1)`` computed by the caller
            (the trainer computes it once per step for all its micro-batches, as a leaf whose gradient it
            accumulates and then propagates once); None: computed here from ``verts``.
        depth_normal: also return the ``depth`` and ``normal`` images (False: the training steps, which use
            neither, skip their two image-sized scatters).

    Returns dict with ``rgb`` [B,H,W,3] (antialiased, composited), ``mask`` [B,H,W] (antialiased
    coverage in [0,1]), ``depth`` [B,H,W] camera z (0 where empty) and ``normal`` [B,H,W,3] unit world
    normals (0 where empty) unless ``depth_normal=False``, ``rast`` [B,H,W,4], ``num_covered`` (int),
    ``pos`` [B,K,4], ``offset_weights`` [P,N].
    """
    rp = rasterize_views(verts, faces, cams, timers=timers, cull_backfaces=cull_backfaces, vertex_attr=vertex_attr)
    return shade_views(rp, shade_fn, background=background, n_samples=n_samples, sigma=sigma, antialias=antialias,
                       generator=generator, timers=timers, shade_chunk=shade_chunk, appearance=appearance,
                       shade_pixels=shade_pixels, shade_checkpoint=shade_checkpoint, shade_budget=shade_budget,
                       depth_normal=depth_normal)


def covered_pixel_ids(cover: torch.Tensor, count: int) -> torch.Tensor:
    """The flat ids (int64 [count], ascending) of the True entries of ``cover`` (any shape), given their
    number: equal to ``cover.reshape(-1).nonzero().squeeze(1)`` without the host sync of ``nonzero`` (an
    inclusive cumsum gives each True entry its slot; the False entries all go to one spare slot, dropped)."""
    m = cover.reshape(-1)
    slot = torch.where(m, torch.cumsum(m, 0) - 1, count)
    buf = torch.empty(count + 1, dtype=torch.int64, device=m.device)
    buf.scatter_(0, slot, torch.arange(m.numel(), device=m.device))
    return buf[:count]


@dataclass
class RasterPass:
    """The first half of :func:`render_mesh` (:func:`rasterize_views`): everything before the covered pixels
    are known. ``count`` is their number, queued for a host read that waits only for this pass's own work,
    so a caller can queue more work (the next pass's rasterization) before :func:`shade_views` reads
    it."""

    cams: Cameras
    faces: torch.Tensor  # [F,3] int32
    dtype: torch.dtype
    pos: torch.Tensor  # [B,K,4] clip coordinates
    rast: torch.Tensor  # [B,H,W,4]
    feat: torch.Tensor  # [B,H,W,6] interpolated positions and normals
    dirs: torch.Tensor  # [B,H,W,3] unit pixel ray directions
    cover: torch.Tensor  # [B,H,W] bool
    count: PendingInt


def rasterize_views(verts: torch.Tensor, faces: torch.Tensor, cams: Cameras, *, timers=None,
                    cull_backfaces: bool = False, vertex_attr: Optional[torch.Tensor] = None) -> RasterPass:
    """Clip, rasterize and interpolate ``verts`` / ``faces`` into ``cams`` (arguments as :func:`render_mesh`);
    no host sync."""
    T = timers if timers is not None else _nullctx
    H, W = cams.height, cams.width
    faces = faces.to(torch.int32).contiguous()
    if faces.shape[0] == 0:
        raise EmptyMeshError("render_mesh: the mesh has no faces (SDF has no zero crossing in the grid)")
    with T("clip"):
        pos = cams.world_to_clip(verts)  # [B,K,4]
    with T("rasterize"):
        rast, _ = rasterize(None, pos, faces, (H, W), cull=1 if cull_backfaces else 0)
    with T("interpolate"):
        if vertex_attr is None:
            attr = torch.cat([verts, vertex_normals(verts, faces)], -1).contiguous()  # [K,6]
        else:
            if vertex_attr.shape != (verts.shape[0], 6):
                raise ValueError(f"render_mesh: vertex_attr must be [{verts.shape[0]}, 6], got {list(vertex_attr.shape)}")
            attr = vertex_attr.contiguous()
        feat, _ = interpolate(attr, rast, faces)  # [B,H,W,6]
    with T("offset_sampling"):
        dirs = pixel_ray_dirs(cams)  # [B,H,W,3], no grad
        cover = rast[..., 3] > 0  # [B,H,W]
        count = PendingInt(cover.sum())
    return RasterPass(cams, faces, verts.dtype, pos, rast, feat, dirs, cover, count)


def shade_views(rp: RasterPass, shade_fn: ShadeFn, *, background: torch.Tensor, n_samples: int = 1,
                sigma: Optional[torch.Tensor] = None, antialias: bool = True,
                generator: Optional[torch.Generator] = None, timers=None, shade_chunk: int = 0,
                appearance: Optional[torch.Tensor] = None, shade_pixels: bool = False,
                shade_checkpoint: bool = False, shade_budget: int = 0, depth_normal: bool = True) -> dict:
    """The second half of :func:`render_mesh` (arguments and result as there): reads the covered-pixel
    count, then offset sampling, shading, blending, antialias."""
    T = timers if timers is not None else _nullctx
    cams, faces, rast, pos, feat, dirs, cover = rp.cams, rp.faces, rp.rast, rp.pos, rp.feat, rp.dirs, rp.cover
    B, H, W = len(cams), cams.height, cams.width
    dtype, dev = rp.dtype, rast.device
    bg_fn = background if callable(background) and not isinstance(background, torch.Tensor) else None
    if bg_fn is None:
        bg = background.to(device=dev, dtype=dtype).reshape(-1, 1, 1, 3)  # [3] or one per view [B,3]

    with T("offset_sampling"):
        P = rp.count.value()  # waits for the rasterization only
        flat = covered_pixel_ids(cover, P)  # covered pixel ids into B*H*W
        # one gather of both attributes (index_select: its backward is one index_add into a [B*H*W, 6]
        # buffer -- pixel ids are unique, so deterministic -- instead of two sort-based advanced-indexing
        # backwards, two zero-filled slice gradients and their sum over the whole image)
        fs = torch.index_select(feat.reshape(-1, 6), 0, flat)  # [P,6]
        x_s = fs[:, 0:3]
        n_s = fs[:, 3:6]
        n_s = n_s / n_s.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        d_s = dirs.reshape(-1, 3)[flat]
        b_s = flat // (H * W)
        o_s = cams.c2w[:, :3, 3][b_s]
        t0 = ((x_s - o_s) * d_s).sum(-1)
        if n_samples > 1:
            xs, _ts, w = offset_sample(t0, n_s, o_s, d_s, sigma, n_samples, generator=generator)
        else:
            xs = (o_s + t0[:, None] * d_s)[:, None]  # [P,1,3]: the surface point on the pixel ray
            w = torch.ones(P, 1, dtype=dtype, device=dev)
    N = xs.shape[1]
    stored = None  # samples whose shading activations are kept (None: all); the rest are checkpointed
    if torch.is_grad_enabled():
        if shade_checkpoint:
            stored = 0
        elif shade_budget and P * N > shade_budget:
            stored = int(shade_budget)
    with T("color_mlp"):
        if shade_pixels:
            args = [xs, d_s, n_s]
            if appearance is not None:
                a = appearance.to(dev)
                args.append(a[b_s] if a.shape[0] == B else a[:1].expand(P, a.shape[1]))
            c = _shade_rows(shade_fn, args, P, N, shade_chunk, stored).reshape(P * N, 3)
        else:
            c = _shade_samples(shade_fn, xs, d_s, n_s, appearance, b_s, B, shade_chunk, stored)
    with T("blend"):
        rgb_p = (w[..., None] * c.reshape(P, N, 3)).sum(1)  # [P,3]
        if bg_fn is None:
            img = bg.expand(B, H, W, 3).reshape(-1, 3)
        else:  # background model at the uncovered pixels only
            empty = covered_pixel_ids(~cover, B * H * W - P)  # the uncovered ids, without nonzero's sync
            img = torch.zeros(B * H * W, 3, dtype=dtype, device=dev)
            img = img.index_put((empty,), bg_fn(dirs.reshape(-1, 3)[empty]).to(dtype))
        img = img.index_put((flat,), rgb_p)  # out-of-place: differentiable scatter
        alpha = cover.to(dtype)[..., None]
        img = torch.cat([img.reshape(B, H, W, 3), alpha], -1).contiguous()
    if antialias:
        with T("antialias"):
            img = aa_op(img, rast, pos, faces)
    out = {
        "rgb": img[..., 0:3],
        "mask": img[..., 3],
        "rast": rast,
        "pos": pos,
        "num_covered": P,
        "offset_weights": w,
    }
    if depth_normal:
        with torch.no_grad():
            fwd = cams.c2w[:, :3, 2][b_s]
            depth = torch.zeros(B * H * W, dtype=dtype, device=dev)
            depth[flat] = ((x_s - o_s) * fwd).sum(-1)
        normal = torch.zeros(B * H * W, 3, dtype=dtype, device=dev).index_put((flat,), n_s)
        out["depth"] = depth.reshape(B, H, W)
        out["normal"] = normal.reshape(B, H, W, 3)
    return out


def _shade_rows(shade_fn, args, rows: int, per_row: int, chunk: int, stored) -> torch.Tensor:
    """``cat_r shade_fn(*[t[r] for t in args])`` over row ranges of the ``rows`` rows (``per_row`` samples
    each; ``chunk`` and ``stored`` count samples): with ``stored`` None all rows plainly, in chunks of
    ``chunk`` (0: one call); otherwise the first ``stored // per_row`` rows in one plain call (their
    activations kept for the backward) and the rest in chunks of ``chunk`` (0: 2^20) under
    ``torch.utils.checkpoint`` (recomputed in the backward pass)."""
    per_row = max(int(per_row), 1)
    if stored is None or rows == 0:  # (nothing to checkpoint in an empty batch)
        step = max(1, chunk // per_row) if chunk else rows
        if rows <= step:
            return shade_fn(*args)
        return torch.cat([shade_fn(*[t[s:s + step] for t in args]) for s in range(0, rows, step)], 0)
    keep = min(int(stored) // per_row, rows)
    step = max(1, (chunk or (1 << 20)) // per_row)
    parts = [shade_fn(*[t[:keep] for t in args])] if keep > 0 else []
    parts += [tuc.checkpoint(shade_fn, *[t[s:s + step] for t in args], use_reentrant=False)
              for s in range(keep, rows, step)]
    return parts[0] if len(parts) == 1 else torch.cat(parts, 0)


def _shade_samples(shade_fn, xs, d_s, n_s, appearance, b_s, B: int, shade_chunk: int, stored=None) -> torch.Tensor:
    """Per-sample shading (``render_mesh`` with ``shade_pixels=False``): every argument expanded to the
    P*N samples -> rgb [P*N,3]; ``shade_chunk`` / ``stored`` as :func:`_shade_rows`."""
    P, N = xs.shape[0], xs.shape[1]
    xq = xs.reshape(-1, 3)
    dq = d_s[:, None].expand(P, N, 3).reshape(-1, 3)
    nq = n_s[:, None].expand(P, N, 3).reshape(-1, 3)
    args = [xq, dq, nq]
    if appearance is not None:
        a = appearance.to(xs.device)
        a_s = a[b_s] if a.shape[0] == B else a[:1].expand(P, a.shape[1])
        args.append(a_s[:, None].expand(P, N, a.shape[1]).reshape(P * N, a.shape[1]))
    return _shade_rows(shade_fn, args, xq.shape[0], 1, shade_chunk, stored)



@torch.no_grad()
def render_vertex_colors(verts: torch.Tensor, faces: torch.Tensor, cams: Cameras, colors: torch.Tensor, background,
                         antialias: bool = True) -> dict:
    """Rasterize a mesh (``verts`` [K,3], ``faces`` [F,3]) into ``cams`` with per-vertex colours ``colors``
    [K,3] (the extracted-mesh / diffuse-albedo protocol); ``background`` [3] or a callable of the pixel ray
    directions (as :func:`render_mesh`). Returns ``rgb`` [B,H,W,3], ``mask`` [B,H,W] (antialiased),
    ``depth`` [B,H,W] camera z and ``normal`` [B,H,W,3] unit world normals (0 where empty)."""
    faces = faces.to(torch.int32).contiguous()
    pos = cams.world_to_clip(verts)
    rast, _ = rasterize(None, pos, faces, (cams.height, cams.width))
    vn = vertex_normals(verts, faces)
    attr = torch.cat([colors.to(verts.dtype), vn, verts], -1).contiguous()
    feat, _ = interpolate(attr, rast, faces)
    cover = (rast[..., 3:4] > 0).to(verts.dtype)
    if callable(background) and not isinstance(background, torch.Tensor):
        d = pixel_ray_dirs(cams)
        bg = background(d.reshape(-1, 3)).to(verts.dtype).reshape(d.shape)
    else:
        bg = background.to(verts.dtype).reshape(1, 1, 1, 3)
    img = torch.cat([feat[..., 0:3] * cover + bg * (1 - cover), cover], -1).contiguous()
    if antialias:
        img = aa_op(img, rast, pos, faces)
    o = cams.c2w[:, None, None, :3, 3]
    fwd = cams.c2w[:, None, None, :3, 2]
    depth = ((feat[..., 6:9] - o) * fwd).sum(-1) * cover[..., 0]
    n = feat[..., 3:6]
    n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return {"rgb": img[..., 0:3], "mask": img[..., 3], "depth": depth, "normal": n * cover}
