"""GLB export with vertex colours, texture baking (xatlas UVs, UV-space rasterization, dilation) and the
textured GLB / OBJ export, rendered back through the rasterizer."""

import json
import os
import types

import numpy as np
import pytest
import torch

from adele.cameras import Cameras, look_at


def test_dilate_fills_only_next_to_filled_texels():
    from adele.eval.texture import dilate

    tex = torch.zeros(7, 7, 3)
    filled = torch.zeros(7, 7, dtype=torch.bool)
    tex[3, 3] = torch.tensor([1.0, 0.5, 0.25])
    filled[3, 3] = True
    tex[3, 5] = torch.tensor([0.0, 0.5, 0.75])
    filled[3, 5] = True
    out = dilate(tex, filled, 1)
    assert torch.equal(out[3, 3], tex[3, 3]) and torch.equal(out[3, 5], tex[3, 5])  # filled texels kept
    assert torch.allclose(out[2, 2], tex[3, 3])  # one filled neighbour: its value
    assert torch.allclose(out[3, 4], (tex[3, 3] + tex[3, 5]) / 2)  # two: their mean
    assert torch.equal(out[0, 0], torch.zeros(3))  # two texels away: untouched after one pass
    assert torch.allclose(dilate(tex, filled, 3)[0, 0], tex[3, 3])


def test_uv_clip_puts_v_up_at_the_top_row():
    from adele.eval.texture import uv_clip

    c = uv_clip(torch.tensor([[0.0, 1.0], [1.0, 0.0]]))
    assert c.shape == (1, 2, 4)
    assert c[0, 0].tolist() == [-1.0, -1.0, 0.0, 1.0]  # (u, v) = (0, 1): left, top row (y_ndc = -1)
    assert c[0, 1].tolist() == [1.0, 1.0, 0.0, 1.0]


class _PositionColour(torch.nn.Module):
    """A stand-in for AdeleFields whose colour is a smooth function of the position only (so its
    hemisphere average, the albedo, is that function): rgb = 0.5 + 0.4 sin(3 x)."""

    unisdf = True  # bake through shade()

    @staticmethod
    def colour(x):
        return 0.5 + 0.4 * torch.sin(3.0 * x)

    def shade(self, x, view_dir, normal):
        return self.colour(x)


def test_baked_texture_renders_like_the_colour_function(tmp_path):
    """A sphere textured by bake_texture from a known colour function renders (texture lookup at the
    interpolated UVs) like the same sphere drawn with that function at its vertices, and round-trips
    through the GLB and OBJ writers."""
    pytest.importorskip("xatlas")
    import trimesh

    from adele.eval.texture import bake_texture, load_textured, render_textured, write_textured
    from adele.render.mesh import render_vertex_colors

    m = trimesh.creation.icosphere(subdivisions=3, radius=0.5)
    v = torch.tensor(m.vertices, dtype=torch.float32)
    f = torch.tensor(m.faces, dtype=torch.int32)
    fields = _PositionColour()
    tr = types.SimpleNamespace(fields=fields, cfg=types.SimpleNamespace(eval=types.SimpleNamespace(albedo_directions=4)))
    tm = bake_texture(tr, v, f, size=256)
    assert tm.texture.shape == (256, 256, 3) and len(tm.faces) == len(f)
    assert np.allclose(tm.verts, m.vertices[tm.vmap], atol=1e-6)
    assert tm.uv.min() >= 0 and tm.uv.max() <= 1
    K = torch.tensor([[60.0, 0, 32], [0, 60.0, 32], [0, 0, 1]])
    cams = Cameras(torch.stack([look_at((0, 0, 2.0), (0, 0, 0)), look_at((1.5, 1.0, 0.8), (0, 0, 0))]),
                   K.expand(2, 3, 3).clone(), 64, 64)
    bg = torch.ones(3)
    r_tex = render_textured(tm, cams, bg)
    r_vc = render_vertex_colors(v, f, cams, fields.colour(v), bg)
    inside = (r_tex["mask"] > 0.99) & (r_vc["mask"] > 0.99)
    assert inside.float().mean() > 0.1
    err = (r_tex["rgb"] - r_vc["rgb"]).abs()[inside]
    assert err.mean() < 0.01 and err.max() < 0.08  # vertex colours interpolate linearly, the texture is finer
    d = str(tmp_path / "out")
    for name in ("t.glb", "t.obj"):
        written = write_textured(os.path.join(d, name), tm)
        assert all(os.path.isfile(p) for p in written)
        back = load_textured(os.path.join(d, name))
        assert np.array_equal(back.texture, tm.texture)
        assert len(back.faces) == len(tm.faces)
        r2 = render_textured(back, cams, bg)
        assert (r2["rgb"] - r_tex["rgb"]).abs().max() < 1e-4
    assert sorted(os.listdir(d)) == ["t.glb", "t.mtl", "t.obj", "t_albedo.png"]


@pytest.mark.slow  # (the shared finished run trains 60 iterations first)
def test_export_glb_with_vertex_colours(finished_run):
    import trimesh

    from adele.eval.export import main

    out = os.path.join(finished_run, "m.glb")
    assert main([finished_run, "--format", "glb", "--out", out]) == 0
    g = trimesh.load(out, force="mesh", process=False)
    ply = trimesh.load(os.path.join(finished_run, "mesh.ply"), process=False)
    assert len(g.faces) == len(ply.faces) and len(g.vertices) == len(ply.vertices)
    assert np.allclose(g.vertices, ply.vertices, atol=1e-6)
    assert g.visual.kind == "vertex"
    assert np.array_equal(np.asarray(g.visual.vertex_colors), np.asarray(ply.visual.vertex_colors))
    assert np.asarray(g.visual.vertex_colors)[:, :3].std() > 1  # not a constant default colour


@pytest.mark.slow
def test_export_rejects_bad_format_options(finished_run, tmp_path, monkeypatch, capsys):
    from adele.eval.export import main

    before = sorted(os.listdir(finished_run))
    assert main([finished_run, "--out", str(tmp_path / "m.stl")]) == 2
    assert main([finished_run, "--out", str(tmp_path / "m.ply"), "--format", "glb"]) == 2
    assert main([finished_run, "--texture", "256"]) == 2  # ply cannot hold a texture
    assert "--texture needs" in capsys.readouterr().err
    assert main([finished_run, "--texture", "8", "--format", "glb"]) == 2
    assert main([finished_run, "--texture", "256", "--format", "glb", "--no-albedo"]) == 2
    monkeypatch.setitem(__import__("sys").modules, "xatlas", None)  # the [texture] extra not installed
    assert main([finished_run, "--texture", "256", "--format", "glb"]) == 2
    assert "adele[texture]" in capsys.readouterr().err
    assert sorted(os.listdir(finished_run)) == before and os.listdir(tmp_path) == []


@pytest.mark.slow
def test_textured_glb_renders_within_half_a_db_of_the_vertex_albedo(finished_run, capsys):
    """adele-export --texture: the GLB and OBJ reload with their texture; the GLB rendered at the test
    views (texture looked up at interpolated UVs) scores within 0.5 dB of metrics.json's psnr_albedo."""
    pytest.importorskip("xatlas")
    from adele.eval.export import load_run, main
    from adele.eval.metrics import psnr
    from adele.eval.texture import load_textured, render_textured

    glb = os.path.join(finished_run, "tex.glb")
    assert main([finished_run, "--texture", "256", "--out", glb]) == 0
    obj = os.path.join(finished_run, "tex.obj")
    assert main([finished_run, "--texture", "256", "--out", obj]) == 0
    assert "tex_albedo.png" in capsys.readouterr().out
    tm = load_textured(glb)
    tm_obj = load_textured(obj)
    assert tm.texture.shape == (256, 256, 3) and np.array_equal(tm.texture, tm_obj.texture)
    assert len(tm.faces) == len(tm_obj.faces)
    cfg, scene, tr, _ = load_run(finished_run)
    views = scene.test
    r = render_textured(tm, views.cameras, tr.background, antialias=cfg.render.antialias)
    p_tex = float(np.mean([psnr(r["rgb"][b], views.images[b]) for b in range(len(views))]))
    p_alb = json.load(open(os.path.join(finished_run, "metrics.json")))["psnr_albedo"]
    print(f"textured GLB PSNR {p_tex:.3f} dB, vertex albedo {p_alb:.3f} dB")
    assert p_tex > p_alb - 0.5, (p_tex, p_alb)
    assert abs(p_tex - p_alb) < 3.0  # the same colours: not a different image altogether
