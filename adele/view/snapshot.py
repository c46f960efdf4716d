"""A mesh snapshot for the viewer: the trainer's extracted mesh with its diffuse albedo and vertex
normals, copied to host memory so that the viewer can encode and send it on another thread.

Coordinates are the normalised scene's (docs/conventions.md); faces are wound counter-clockwise seen from
outside, normals point outward (to sdf > 0).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

COLOR_MODES = ("vertex colour", "normals")


def srgb_to_linear_u8(c: np.ndarray) -> np.ndarray:
    """uint8 sRGB-encoded colours -> uint8 linear colours (the sRGB transfer function, IEC 61966-2-1)."""
    x = c.astype(np.float64) / 255.0
    lin = np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)
    return (lin * 255.0 + 0.5).astype(np.uint8)


@dataclass
class MeshSnapshot:
    """iteration; verts [V,3] float32; faces [F,3] int32; albedo [V,3] float32 in [0,1]; normals [V,3]
    float32 unit outward."""

    iteration: int
    verts: np.ndarray
    faces: np.ndarray
    albedo: np.ndarray
    normals: np.ndarray

    @property
    def num_vertices(self) -> int:
        return int(self.verts.shape[0])

    @property
    def num_faces(self) -> int:
        return int(self.faces.shape[0])

    def colors(self, mode: str) -> np.ndarray:
        """[V,3] uint8 vertex colours: the albedo (``"vertex colour"``) or the normal mapped from [-1, 1] to
        [0, 255] per axis (``"normals"``)."""
        if mode not in COLOR_MODES:
            raise ValueError(f"colour mode: expected one of {COLOR_MODES}, got {mode!r}")
        c = self.albedo if mode == "vertex colour" else self.normals * 0.5 + 0.5
        return (np.clip(c, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)

    def glb(self, mode: str) -> bytes:
        """Binary glTF for display: :meth:`colors` (sRGB, like the images) converted to the linear vertex
        colours that glTF's COLOR_0 holds, the normals, and a dielectric rough material (metallic 0,
        roughness 1): without a material, glTF viewers (three.js, hence viser) use the specification's
        default, which is fully metallic."""
        import trimesh

        c = srgb_to_linear_u8(self.colors(mode))
        vis = trimesh.visual.TextureVisuals(
            material=trimesh.visual.material.PBRMaterial(name="vertex_colour", metallicFactor=0.0, roughnessFactor=1.0))
        vis.vertex_attributes["color"] = np.concatenate([c, np.full((len(c), 1), 255, np.uint8)], 1)
        m = trimesh.Trimesh(vertices=self.verts, faces=self.faces, vertex_normals=self.normals, visual=vis,
                            process=False)
        return m.export(file_type="glb", include_normals=True)


@torch.no_grad()
def take_snapshot(tr, n_dirs: int, mesh=None) -> MeshSnapshot:
    """Trainer ``tr``'s current mesh (``mesh``, an ``MTMesh``, or else extracted here: marching tets, no
    grad) with its albedo baked with ``n_dirs`` hemisphere directions
    (:func:`adele.eval.albedo.bake_fields_albedo`), copied to the host. An empty mesh gives a snapshot
    with no vertices."""
    from adele.eval.albedo import bake_fields_albedo
    from adele.render.mesh import vertex_normals

    if mesh is None:
        mesh = tr.extract_mesh(grad=False)
    v, f = mesh.verts.detach(), mesh.faces
    if mesh.num_faces == 0:
        z = np.zeros((0, 3), np.float32)
        return MeshSnapshot(int(tr.iteration), z, np.zeros((0, 3), np.int32), z, z)
    vn = vertex_normals(v, f)
    vn = vn / vn.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    alb = bake_fields_albedo(tr.fields, v, vn, n_dirs=n_dirs).clamp(0, 1)
    return MeshSnapshot(int(tr.iteration), v.cpu().numpy().astype(np.float32), f.cpu().numpy().astype(np.int32),
                        alb.cpu().numpy(), vn.cpu().numpy().astype(np.float32))
