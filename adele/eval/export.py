"""``adele-export``: extract the mesh (PLY, OBJ or GLB) from a checkpoint at any iteration.

    adele-export RUN_DIR [--iteration N | --checkpoint PATH] [--out mesh.ply] [--format ply|obj|glb]
                 [--texture SIZE] [--no-albedo] [--world] [--min-component-faces K] [--device cpu]
                 [--trust-legacy-checkpoint]

The mesh is marching tets of the checkpoint's SDF on its tet grid (cage forced positive, so it is
closed), in normalised scene coordinates (docs/conventions.md) unless ``--world`` maps it back to the
dataset's original coordinates (``Scene.normalization`` inverse; DTU: millimetres). Vertex colours are
the diffuse albedo baked from the colour network (32 cosine-weighted hemisphere directions) unless
``--no-albedo``. ``--min-component-faces K`` drops connected components of fewer than K faces (small
floaters; whole closed components go, so the result stays watertight).

``--format`` (default: the extension of ``--out``, else ply): GLB is written by trimesh with the albedo as
vertex colours (glTF COLOR_0). ``--texture SIZE`` (GLB or OBJ, needs the ``[texture]`` extra) instead
unwraps the mesh with xatlas and bakes the albedo into a SIZE x SIZE texture (:mod:`adele.eval.texture`):
a GLB with a PBR baseColorTexture, or an OBJ with ``<stem>.mtl`` and ``<stem>_albedo.png`` beside it.

Checkpoints are read without running code (:mod:`adele.train.checkpoint`): without ``--iteration`` /
``--checkpoint`` the newest readable one is used (a truncated newer one is reported and skipped); a
file that pickles Python objects is refused, an older adele's checkpoint only loads with
``--trust-legacy-checkpoint``, which also rewrites it in the safe format. Bad arguments exit with
status 2 and a message naming the file; a checkpoint whose mesh is empty exits with status 1.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys

import numpy as np
import torch
import trimesh

from adele.cameras import Cameras, look_at
from adele.config import load_config
from adele.data import load_scene
from adele.data.scene import Scene, Views
from adele.eval.albedo import bake_albedo
from adele.eval.mesh_quality import drop_small_components
from adele.eval.texture import bake_texture, write_textured
from adele.model.bundle import ModelBundle
from adele.render.mesh import vertex_normals
from adele.train import checkpoint as ckpt

log = logging.getLogger("adele.eval")
FORMATS = ("ply", "obj", "glb")
MIN_TEXTURE, MAX_TEXTURE = 16, 16384


def load_run(run_dir: str, checkpoint: str | None = None, iteration: int | None = None, device="cpu",
             load_data: bool = True, overrides=None, trust_legacy: bool = False, warn=None):
    """(cfg, scene or a stub, the checkpoint's :class:`~adele.model.bundle.ModelBundle`, checkpoint path) for a
    run directory (no trainer is built: :meth:`ModelBundle.for_scene`).

    The checkpoint (``checkpoint``: a file or directory; else ``run_dir/checkpoints``, of ``iteration`` or
    the newest readable) is read before the scene; ``warn(message)`` (default: a logged warning) hears of
    skipped unreadable checkpoints and of a trusted legacy checkpoint rewritten in the safe format. Raises
    ``FileNotFoundError``, ``ValueError`` (config, data) or ``RuntimeError`` (checkpoint) naming the file."""
    warn = warn or log.warning
    if not os.path.isdir(run_dir):
        raise FileNotFoundError(f"run directory not found: {run_dir}")
    cfg_path = os.path.join(run_dir, "config.yaml")
    if not os.path.isfile(cfg_path):
        raise FileNotFoundError(f"{run_dir} is not an adele run directory (no config.yaml)")
    cfg = load_config(cfg_path, overrides)
    found = ckpt.open_checkpoint(checkpoint if checkpoint is not None else os.path.join(run_dir, "checkpoints"),
                                 iteration if checkpoint is None else None, trust_legacy=trust_legacy)
    for _, why in found.skipped:
        warn(f"{why}; using an earlier checkpoint")
    checkpoint = found.path
    scene = None
    if load_data:
        scene_dir = os.path.join(run_dir, "scene")
        if cfg.data.format == "synthetic" and os.path.isdir(scene_dir) and not cfg.data.path:
            cfg.data.path = scene_dir
        scene = load_scene(cfg.data)
    else:
        scene = _stub_scene(cfg)
    model = ModelBundle.for_scene(cfg, scene, found.state, device)
    if found.legacy:  # loaded fine: rewrite it so that it needs no trust next time
        ckpt.migrate_legacy(found)
        warn(f"rewrote {found.path} in the safe checkpoint format ({ckpt.FORMAT})")
    return cfg, scene, model, checkpoint


def _stub_scene(cfg):
    """A one-view placeholder scene (for mesh export without the dataset on disk)."""
    cams = Cameras(look_at((0, 0, 1.0), (0, 0, 0))[None], torch.tensor([[[8.0, 0, 4], [0, 8.0, 4], [0, 0, 1]]]), 8, 8)
    v = Views(torch.zeros(1, 8, 8, 3), None, cams, ["stub"])
    return Scene("stub", v, v, torch.ones(3), torch.eye(4, dtype=torch.float64))


def write_mesh(path: str, verts, faces, colors=None) -> None:
    """Write a PLY/OBJ (by extension) atomically; ``colors`` [K,3] float in [0,1] -> uint8 vertex colours."""
    v = verts.detach().cpu().numpy() if isinstance(verts, torch.Tensor) else np.asarray(verts)
    f = faces.detach().cpu().numpy() if isinstance(faces, torch.Tensor) else np.asarray(faces)
    kw = {}
    if colors is not None:
        c = colors.detach().cpu().numpy() if isinstance(colors, torch.Tensor) else np.asarray(colors)
        c8 = (np.clip(c, 0, 1) * 255 + 0.5).astype(np.uint8)
        kw["vertex_colors"] = np.concatenate([c8, np.full((len(c8), 1), 255, np.uint8)], 1)
    m = trimesh.Trimesh(vertices=v.astype(np.float64), faces=f.astype(np.int64), process=False, **kw)
    ext = os.path.splitext(path)[1].lower().lstrip(".") or "ply"
    tmp = f"{path}.tmp.{ext}"
    m.export(tmp, file_type=ext)
    os.replace(tmp, path)


def export_mesh(tr, path: str, albedo: bool = True, world: bool = False, normalization=None,
                min_component_faces: int = 0, texture: int = 0, progress: bool = False) -> dict:
    """Extract and write the mesh of a loaded model (``tr``: a :class:`~adele.model.bundle.ModelBundle`) (format by ``path``'s extension: .ply, .obj, .glb);
    returns counts (``removed_components``: those with fewer than ``min_component_faces`` faces, dropped
    before writing). ``texture`` > 0: a ``texture`` x ``texture`` baked albedo texture instead of vertex
    colours (.glb or .obj; ``files`` lists what was written)."""
    with torch.no_grad():
        mesh = tr.extract_mesh(grad=False)
        if mesh.num_faces == 0:
            raise RuntimeError("the checkpoint's SDF gives an empty mesh (one sign at every grid vertex)")
        v, f = mesh.verts.detach(), mesh.faces
        removed = 0
        if min_component_faces > 1:
            vn, fn, removed = drop_small_components(v, f, min_component_faces)
            if len(fn) == 0:
                raise RuntimeError(f"--min-component-faces {min_component_faces} removes every component")
            v = torch.from_numpy(vn).to(v)
            f = torch.from_numpy(fn).to(device=mesh.faces.device, dtype=mesh.faces.dtype)
        if world and normalization is None:
            raise ValueError("--world needs the scene normalisation")
        inv = torch.linalg.inv(normalization.to(torch.float64)) if world else None

        def to_world(x):  # normalised -> the dataset's coordinates ([N,3] tensor)
            return (x.double().cpu() @ inv[:3, :3].T + inv[:3, 3]).float()

        if texture:
            tm = bake_texture(tr, v, f, size=int(texture), progress=progress)
            if world:
                tm.verts = to_world(torch.from_numpy(tm.verts)).numpy()
            files = write_textured(path, tm)
            return {"path": path, "num_vertices": int(len(tm.verts)), "num_faces": int(len(tm.faces)),
                    "removed_components": removed, "files": files}
        col = None
        if albedo:
            col = bake_albedo(v, vertex_normals(v, f), tr.fields.shade, n_dirs=tr.cfg.eval.albedo_directions).clamp(0, 1)
        if world:
            v = to_world(v)
    os.makedirs(os.path.dirname(os.path.abspath(path)) or ".", exist_ok=True)
    write_mesh(path, v, f, col)
    return {"path": path, "num_vertices": int(v.shape[0]), "num_faces": int(f.shape[0]),
            "removed_components": removed, "files": [path]}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="adele-export",
                                description="Export the mesh of an adele checkpoint (PLY/OBJ/GLB, optionally textured).")
    p.add_argument("run_dir", help="run directory (with config.yaml and checkpoints/)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--iteration", "-i", type=int, default=None, help="checkpoint iteration (default: latest)")
    g.add_argument("--checkpoint", default=None, help="explicit checkpoint file")
    p.add_argument("--out", "-o", default=None,
                   help="output .ply, .obj or .glb (default: RUN_DIR/mesh_<iter>.<format>)")
    p.add_argument("--format", "-f", default=None, choices=FORMATS,
                   help="mesh format (default: --out's extension, else ply)")
    p.add_argument("--texture", type=int, default=0, metavar="SIZE",
                   help="bake the albedo into a SIZE x SIZE texture (xatlas UVs; glb or obj)")
    p.add_argument("--no-albedo", action="store_true", help="no baked vertex colours")
    p.add_argument("--world", action="store_true", help="write in the dataset's original coordinates")
    p.add_argument("--min-component-faces", type=int, default=0, metavar="K",
                   help="drop connected components with fewer than K faces (floaters)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--trust-legacy-checkpoint", action="store_true",
                   help="accept a checkpoint of an older adele (pickled numpy arrays; only if you wrote it "
                   "yourself) and rewrite it in the safe format")
    a = p.parse_args(argv)
    from adele.cliargs import output_file

    def fail(msg: str) -> int:
        print(f"adele-export: error: {msg}", file=sys.stderr)
        return 2

    if a.min_component_faces < 0:
        return fail(f"--min-component-faces must be >= 0, got {a.min_component_faces}")
    ext = os.path.splitext(a.out)[1].lower().lstrip(".") if a.out else None
    if ext is not None and ext not in FORMATS:
        return fail(f"--out {a.out}: expected a {'/'.join('.' + f for f in FORMATS)} file")
    if ext and a.format and ext != a.format:
        return fail(f"--out {a.out} does not match --format {a.format}")
    if a.out is not None:
        msg = output_file(a.out, "--out", make_parents=True)
        if msg:
            return fail(msg)
    fmt = a.format or ext or "ply"
    if a.texture:
        if not MIN_TEXTURE <= a.texture <= MAX_TEXTURE:
            return fail(f"--texture must be in {MIN_TEXTURE}..{MAX_TEXTURE}, got {a.texture}")
        if fmt not in ("glb", "obj"):
            return fail(f"--texture needs --format glb or obj, got {fmt}")
        if a.no_albedo:
            return fail("--texture bakes the albedo; it cannot be combined with --no-albedo")
        try:
            from adele.eval.texture import require_xatlas

            require_xatlas()
        except ImportError as e:
            return fail(str(e))
    try:
        cfg, scene, tr, path = load_run(a.run_dir, a.checkpoint, a.iteration, a.device, load_data=a.world,
                                        trust_legacy=a.trust_legacy_checkpoint,
                                        warn=lambda m: print(f"adele-export: warning: {m}", file=sys.stderr))
    except (FileNotFoundError, RuntimeError, ValueError) as e:
        return fail(str(e))
    out = a.out or os.path.join(a.run_dir, f"mesh_{tr.iteration:07d}.{fmt}")
    try:
        info = export_mesh(tr, out, albedo=not a.no_albedo, world=a.world,
                           normalization=scene.normalization if a.world else None,
                           min_component_faces=a.min_component_faces, texture=a.texture, progress=True)
    except RuntimeError as e:
        print(f"adele-export: error: {e}", file=sys.stderr)
        return 1
    print(f"adele-export: {path} (iteration {tr.iteration}) -> {info['path']}: "
          f"{info['num_vertices']} vertices, {info['num_faces']} faces"
          + (f" ({info['removed_components']} small components removed)" if info["removed_components"] else "")
          + (f", {a.texture}x{a.texture} texture" if a.texture else ""))
    if len(info["files"]) > 1:
        print("adele-export: wrote " + ", ".join(info["files"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
