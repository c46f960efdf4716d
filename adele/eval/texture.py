"""Textured meshes: an xatlas UV atlas and the diffuse albedo baked into a texture (the ``[texture]`` extra).

UV convention (OBJ / trimesh): ``uv`` [V,2] in [0, 1], u to the right, **v up**: (0, 0) is the bottom-left
corner of the texture image and (0, 1) its top-left; texture images are [S,S,3] with row 0 at the top
(docs/conventions.md). glTF stores v down; trimesh converts on GLB export and import.

Baking (:func:`bake_texture`):

1. xatlas cuts the mesh into charts and packs them into one ``size`` x ``size`` atlas (``padding`` texels
   between charts, bilinear-safe borders). Vertices on chart seams are duplicated: the textured mesh has
   ``V' >= V`` vertices (``vmap`` [V'] gives each one's original vertex) and the same faces.
2. The mesh is rasterized in UV space with adele's Warp rasterizer: clip position (2u - 1, 1 - 2v, 0, 1)
   per vertex, so texel (row i, column j) is covered by the triangle containing its centre, and its
   barycentrics interpolate the 3D position and the vertex normal there (w = 1: linear interpolation).
3. :func:`adele.eval.albedo.bake_fields_albedo` evaluates the colour network at each covered texel's point
   and normal (cosine-weighted hemisphere average, as for the vertex albedo of ``psnr_albedo``).
4. Empty texels next to covered ones are filled with the mean of their covered 8-neighbours, ``dilate``
   times, so bilinear lookups at chart borders do not blend in the background of the atlas.

:func:`render_textured` draws such a mesh through the rasterizer path of
:func:`adele.render.mesh.render_vertex_colors`, with the colour looked up in the texture at the
interpolated UVs (bilinear) instead of interpolated vertex colours.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch


@dataclass
class TexturedMesh:
    """verts [V,3] float32, faces [F,3] int32 (outward counter-clockwise), uv [V,2] float32 (module
    docstring), texture [S,S,3] uint8 (row 0 at the top); vmap [V] int64: original vertex of each vertex
    (None when loaded from a file)."""

    verts: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    texture: np.ndarray
    vmap: Optional[np.ndarray] = None


def require_xatlas():
    """The xatlas module, or ImportError with the install hint."""
    try:
        import xatlas
    except ImportError:
        raise ImportError("texture baking needs xatlas: pip install 'adele[texture]'") from None
    return xatlas


def unwrap(verts: np.ndarray, faces: np.ndarray, size: int, padding: int = 4):
    """xatlas charts packed into one ``size`` x ``size`` atlas. ``verts`` [V,3], ``faces`` [F,3] ->
    (vmap [V'] int64, faces [F,3] int32 into the new vertices, uv [V',2] float32 in [0,1], v up)."""
    xatlas = require_xatlas()
    atlas = xatlas.Atlas()
    atlas.add_mesh(np.ascontiguousarray(verts, np.float32), np.ascontiguousarray(faces, np.uint32))
    po = xatlas.PackOptions()
    po.resolution = int(size)
    po.padding = int(padding)
    po.bilinear = True
    atlas.generate(pack_options=po)
    if atlas.atlas_count != 1:
        raise RuntimeError(f"xatlas packed the charts into {atlas.atlas_count} atlases of {size}^2 texels; "
                           "use a larger --texture size")
    vmap, f, uv = atlas[0]
    return vmap.astype(np.int64), f.astype(np.int32), uv.astype(np.float32)


def uv_clip(uv: torch.Tensor) -> torch.Tensor:
    """[V,2] UVs (v up) -> [1,V,4] clip positions (2u - 1, 1 - 2v, 0, 1): texture row 0 (v = 1) at y_ndc = -1."""
    one = torch.ones_like(uv[:, :1])
    return torch.cat([2 * uv[:, :1] - 1, 1 - 2 * uv[:, 1:2], 0 * one, one], -1)[None].contiguous()


def dilate(tex: torch.Tensor, filled: torch.Tensor, iterations: int) -> torch.Tensor:
    """Grow ``tex`` [S,S,C] from its ``filled`` [S,S] bool texels into empty ones: each pass sets every empty
    texel with a filled 8-neighbour to the neighbours' mean. Returns a new tensor."""
    tex = tex.clone()
    filled = filled.clone()
    C = tex.shape[-1]
    k = torch.ones(1, 1, 3, 3, dtype=tex.dtype, device=tex.device)
    for _ in range(int(iterations)):
        if bool(filled.all()):
            break
        w = filled.to(tex.dtype)[None, None]
        s = torch.nn.functional.conv2d((tex * w[0, 0, ..., None]).permute(2, 0, 1)[:, None], k, padding=1)[:, 0]
        c = torch.nn.functional.conv2d(w, k, padding=1)[0, 0]
        grow = (~filled) & (c > 0)
        tex[grow] = (s.permute(1, 2, 0)[grow] / c[grow][:, None]).reshape(-1, C)
        filled |= grow
    return tex


@torch.no_grad()
def bake_texture(tr, verts: torch.Tensor, faces: torch.Tensor, size: int = 2048, padding: int = 4,
                 n_dirs: Optional[int] = None, dilate_px: Optional[int] = None, progress: bool = False) -> TexturedMesh:
    """Unwrap the mesh (``verts`` [V,3], ``faces`` [F,3] on the trainer's device) and bake the diffuse
    albedo of trainer ``tr``'s colour network into a ``size`` x ``size`` texture (module docstring);
    ``n_dirs`` defaults to ``eval.albedo_directions``, ``dilate_px`` to ``padding + 2``."""
    from adele.eval.albedo import bake_fields_albedo
    from adele.ops.interpolate import interpolate
    from adele.ops.rasterize import rasterize
    from adele.render.mesh import vertex_normals

    dev = verts.device
    n_dirs = int(n_dirs if n_dirs is not None else tr.cfg.eval.albedo_directions)
    vmap, f2, uv = unwrap(verts.cpu().numpy(), faces.cpu().numpy(), size, padding)
    vmap_t = torch.from_numpy(vmap).to(dev)
    f2_t = torch.from_numpy(f2).to(dev)
    uv_t = torch.from_numpy(uv).to(dev)
    vn = vertex_normals(verts, faces.to(torch.int32))
    attr = torch.cat([verts, vn], -1)[vmap_t].contiguous()
    rast, _ = rasterize(None, uv_clip(uv_t), f2_t, (size, size))
    feat, _ = interpolate(attr, rast, f2_t)
    filled = rast[0, ..., 3] > 0
    pts = feat[0][filled]
    col = torch.zeros(int(filled.sum()), 3, device=dev)
    chunk = 1 << 16
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(pts), desc="bake texture", unit="texel", unit_scale=True)
    for s in range(0, len(pts), chunk):
        p = pts[s:s + chunk]
        col[s:s + chunk] = bake_fields_albedo(tr.fields, p[:, :3].contiguous(), p[:, 3:6].contiguous(), n_dirs=n_dirs)
        if bar is not None:
            bar.update(len(p))
    if bar is not None:
        bar.close()
    tex = torch.zeros(size, size, 3, device=dev)
    tex[filled] = col.clamp(0, 1)
    tex = dilate(tex, filled, padding + 2 if dilate_px is None else dilate_px)
    tex8 = (tex * 255.0 + 0.5).clamp(0, 255).to(torch.uint8).cpu().numpy()
    return TexturedMesh(verts[vmap_t].cpu().numpy().astype(np.float32), f2, uv, tex8, vmap)


def _trimesh(tm: TexturedMesh):
    import trimesh
    from PIL import Image

    mat = trimesh.visual.material.PBRMaterial(name="albedo", baseColorTexture=Image.fromarray(tm.texture),
                                              metallicFactor=0.0, roughnessFactor=1.0)
    return trimesh.Trimesh(vertices=tm.verts.astype(np.float64), faces=tm.faces.astype(np.int64), process=False,
                           visual=trimesh.visual.TextureVisuals(uv=tm.uv, material=mat))


def write_textured(path: str, tm: TexturedMesh) -> list:
    """Write ``tm`` as ``.glb`` (PBR baseColorTexture, metallic 0, roughness 1) or ``.obj`` with
    ``<stem>.mtl`` and ``<stem>_albedo.png`` beside it; each file is written to a temporary name and
    renamed. Returns the paths written."""
    import io

    from PIL import Image

    ext = os.path.splitext(path)[1].lower()
    if ext not in (".glb", ".obj"):
        raise ValueError(f"{path}: a textured mesh is written as .glb or .obj")
    d = os.path.dirname(os.path.abspath(path))
    files = {}
    if ext == ".glb":
        files[path] = _trimesh(tm).export(file_type="glb")
    else:
        stem = os.path.splitext(os.path.basename(path))[0]
        png, mtl = f"{stem}_albedo.png", f"{stem}.mtl"
        lines = [f"mtllib {mtl}", "usemtl albedo"]
        lines += [f"v {x:.7g} {y:.7g} {z:.7g}" for x, y, z in tm.verts.tolist()]
        lines += [f"vt {u:.7g} {v:.7g}" for u, v in tm.uv.tolist()]
        lines += [f"f {a}/{a} {b}/{b} {c}/{c}" for a, b, c in (tm.faces.astype(np.int64) + 1).tolist()]
        files[path] = ("\n".join(lines) + "\n").encode()
        files[os.path.join(d, mtl)] = f"newmtl albedo\nKa 0 0 0\nKd 1 1 1\nKs 0 0 0\nillum 1\nmap_Kd {png}\n".encode()
        buf = io.BytesIO()
        Image.fromarray(tm.texture).save(buf, format="PNG")
        files[os.path.join(d, png)] = buf.getvalue()
    os.makedirs(d, exist_ok=True)
    for p, data in files.items():
        tmp = f"{p}.tmp"
        with open(tmp, "wb") as fh:
            fh.write(data)
        os.replace(tmp, p)
    return list(files)


def load_textured(path: str) -> TexturedMesh:
    """Read a textured .glb / .obj (as written by :func:`write_textured`) back through trimesh."""
    import trimesh

    m = trimesh.load(path, force="mesh", process=False)
    vis = m.visual
    if not isinstance(vis, trimesh.visual.TextureVisuals) or vis.uv is None:
        raise ValueError(f"{path}: no texture coordinates")
    mat = vis.material
    img = getattr(mat, "baseColorTexture", None) or getattr(mat, "image", None)
    if img is None:
        raise ValueError(f"{path}: no base colour texture")
    tex = np.array(img.convert("RGB"), dtype=np.uint8)
    return TexturedMesh(np.asarray(m.vertices, np.float32), np.asarray(m.faces, np.int32),
                        np.asarray(vis.uv, np.float32), tex)


@torch.no_grad()
def render_textured(tm: TexturedMesh, cams, background, antialias: bool = True, device="cpu") -> dict:
    """Rasterize ``tm`` for ``cams`` with its texture looked up (bilinear, ``grid_sample``) at the
    perspective-correct interpolated UVs; ``background`` [3] or a callable of the pixel ray directions
    (as :func:`adele.render.mesh.render_vertex_colors`). Returns ``rgb`` [B,H,W,3] and ``mask`` [B,H,W]."""
    from adele.ops.antialias import antialias as aa_op
    from adele.ops.interpolate import interpolate
    from adele.ops.rasterize import rasterize

    cams = cams.to(device)
    verts = torch.from_numpy(tm.verts).to(device)
    faces = torch.from_numpy(tm.faces).to(device=device, dtype=torch.int32).contiguous()
    uv = torch.from_numpy(tm.uv).to(device).contiguous()
    tex = torch.from_numpy(tm.texture).to(device).float().div(255.0).permute(2, 0, 1)[None]  # [1,3,S,S]
    pos = cams.world_to_clip(verts)
    rast, _ = rasterize(None, pos, faces, (cams.height, cams.width))
    uvi, _ = interpolate(uv, rast, faces)  # [B,H,W,2]
    grid = torch.stack([2 * uvi[..., 0] - 1, 1 - 2 * uvi[..., 1]], -1)
    col = torch.nn.functional.grid_sample(tex.expand(len(cams), -1, -1, -1), grid, mode="bilinear",
                                          padding_mode="border", align_corners=False).permute(0, 2, 3, 1)
    cover = (rast[..., 3:4] > 0).to(col.dtype)
    if callable(background) and not isinstance(background, torch.Tensor):
        from adele.render.mesh import pixel_ray_dirs

        d = pixel_ray_dirs(cams)
        bg = background(d.reshape(-1, 3)).to(col.dtype).reshape(d.shape)
    else:
        bg = background.to(device, col.dtype).reshape(1, 1, 1, 3)
    img = torch.cat([col * cover + bg * (1 - cover), cover], -1).contiguous()
    if antialias:
        img = aa_op(img, rast, pos, faces)
    return {"rgb": img[..., 0:3].clamp(0, 1), "mask": img[..., 3]}
