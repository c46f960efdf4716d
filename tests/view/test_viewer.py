"""The web viewer (adele.view): snapshots, the viser server fed by a run directory or a training run,
``adele-view`` errors, and the page in headless chromium (Playwright)."""

import os
import re
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np
import pytest
import torch

CHROMIUM = shutil.which("chromium") or ("/usr/bin/chromium" if os.path.exists("/usr/bin/chromium") else None)
# the brief's flags for a sandbox-less headless chromium without network access, plus software WebGL
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--enable-unsafe-swiftshader"]


def _sphere_snapshot(iteration=7):
    import trimesh

    from adele.view.snapshot import MeshSnapshot

    m = trimesh.creation.icosphere(subdivisions=2, radius=0.5)
    v = np.asarray(m.vertices, np.float32)
    n = v / np.linalg.norm(v, axis=1, keepdims=True)
    return MeshSnapshot(iteration, v, np.asarray(m.faces, np.int32), (v + 0.5).clip(0, 1), n)


def test_snapshot_colours_and_glb():
    import trimesh

    from adele.view.snapshot import srgb_to_linear_u8

    s = _sphere_snapshot()
    assert s.num_vertices == 162 and s.num_faces == 320
    c = s.colors("normals")
    i = int(np.argmax(s.normals[:, 0]))  # the +x pole: normal (1, 0, 0) -> (255, 128, 128)
    assert np.abs(c[i].astype(int) - [255, 128, 128]).max() <= 1
    assert np.array_equal(s.colors("vertex colour"), (s.albedo * 255 + 0.5).astype(np.uint8))
    with pytest.raises(ValueError, match="colour mode"):
        s.colors("depth")
    assert srgb_to_linear_u8(np.array([0, 255, 188], np.uint8)).tolist() == [0, 255, 128]
    scene = trimesh.load(trimesh.util.wrap_as_stream(s.glb("normals")), file_type="glb", process=False)
    g = list(scene.geometry.values())[0]
    assert len(g.vertices) == 162 and len(g.faces) == 320
    assert np.array_equal(g.visual.vertex_attributes["color"][:, :3], srgb_to_linear_u8(c))
    assert g.visual.material.metallicFactor == 0.0  # not the glTF default (metallic)


def test_side_by_side_and_thumbnails():
    from adele.view.server import side_by_side, thumbnails

    a = np.zeros((4, 5, 3), np.uint8)
    out = side_by_side(a, np.full((4, 5, 3), 9, np.uint8), gap=2)
    assert out.shape == (4, 12, 3) and (out[:, 5:7] == 255).all() and (out[:, 7:] == 9).all()
    assert (side_by_side(a, None)[:, -5:] == 128).all()
    t = thumbnails(torch.rand(3, 200, 100, 3), max_side=50)
    assert t.shape == (3, 50, 25, 3) and t.dtype == np.uint8


def test_live_source_keeps_a_bounded_spread_of_snapshots():
    from adele.data.scene import Views
    from adele.view.live import LiveSource
    from tests.eval.test_video import ring_cameras

    cams = ring_cameras(n=2)
    src = LiveSource(Views(torch.rand(2, 30, 40, 3), None, cams, ["a", "b"]), max_snapshots=4)
    assert src.view_names == ["view 0: a", "view 1: b"] and src.gt(1).shape == (30, 40, 3)
    for it in range(10, 70, 10):
        src.add(_sphere_snapshot(it), {0: np.zeros((30, 40, 3), np.uint8)})
    its = src.iterations()
    assert len(its) <= 4 and its[0] == 10 and its[-1] == 60 and its == sorted(its)
    assert src.render(60, 0) is not None and src.render(60, 1) is None
    assert all(src.render(it, 0) is not None for it in its)
    assert src.mesh(its[-1]).iteration == 60


def test_adele_view_rejects_bad_input(tmp_path, monkeypatch, capsys):
    pytest.importorskip("viser")
    from adele.view.cli import main
    from adele.view.server import check_bindable

    assert main([str(tmp_path)]) == 2  # not a run directory
    assert "config.yaml" in capsys.readouterr().err
    assert main([str(tmp_path), "--port", "70000"]) == 2
    assert main([str(tmp_path), "--host", "no.such.host.invalid"]) == 2
    assert "--host" in capsys.readouterr().err
    with pytest.raises(OSError):
        check_bindable("192.0.2.1")  # TEST-NET-1: not an address of this machine
    monkeypatch.setitem(sys.modules, "viser", None)  # the [viewer] extra not installed
    assert main([str(tmp_path)]) == 2
    assert "adele[viewer]" in capsys.readouterr().err
    assert os.listdir(tmp_path) == []


def test_train_viewer_without_viser_fails_before_writing(tmp_path, monkeypatch, capsys):
    pytest.importorskip("viser")
    from adele.train import cli

    cfg = tmp_path / "c.yaml"
    cfg.write_text("data:\n  format: synthetic\n  synthetic_views: 3\n  synthetic_width: 16\n"
                   "  synthetic_height: 16\ntrain:\n  iterations: 2\n")
    out = tmp_path / "run"
    assert cli.main(["--config", str(cfg), "--out", str(out), "train.viewer=true", "train.viewer_every=0"]) == 2
    assert "train.viewer_every" in capsys.readouterr().err
    monkeypatch.setitem(sys.modules, "viser", None)
    assert cli.main(["--config", str(cfg), "--out", str(out), "train.viewer=true"]) == 2
    assert "adele[viewer]" in capsys.readouterr().err
    assert not out.exists()


def _extract_counts(run_dir, iteration):
    from adele.eval.export import load_run

    _, _, tr, _ = load_run(run_dir, iteration=iteration, load_data=False)
    m = tr.extract_mesh(grad=False)
    return int(m.num_verts), int(m.num_faces)


@pytest.mark.slow
def test_viewer_serves_every_checkpoint_and_the_test_panel(finished_run):
    pytest.importorskip("viser")
    import trimesh

    from adele.view.run_source import RunSource
    from adele.view.server import MeshViewer

    src = RunSource(finished_run)
    v = MeshViewer(src, src.scene.train.cameras, src.scene.train.images, port=0)
    try:
        assert v.url.startswith("http://127.0.0.1:") and v.port > 0
        assert v.wait_idle(120) and not v.errors
        ply = trimesh.load(os.path.join(finished_run, "mesh.ply"), process=False)
        assert v.state == {"iteration": 60, "num_vertices": len(ply.vertices), "num_faces": len(ply.faces),
                           "mode": "vertex colour"}
        assert f"{len(ply.faces)} faces" in v.gui_info.content
        img = v.gui_image.image  # GT | render of test view 0
        W = src.view_cams.width
        assert img.shape == (src.view_cams.height, 2 * W + 4, 3)
        assert np.abs(img[:, W + 4:].astype(int) - 128).max() > 20  # a render, not the grey placeholder
        v.gui_iter.value = 0  # the first checkpoint
        v.gui_mode.value = "normals"
        assert v.wait_idle(120) and not v.errors
        assert v.state["iteration"] == 30 and v.state["mode"] == "normals"
        assert (v.state["num_vertices"], v.state["num_faces"]) == _extract_counts(finished_run, 30)
        assert v.state["num_faces"] != len(ply.faces)
        v.gui_show_cams.value = False
        assert not any(h.visible for h in v._frustums)
        v.gui_show_mesh.value = False
        assert not v.mesh_handle.visible
    finally:
        v.close()


def _canvas_png(page):
    from PIL import Image
    import io

    box = page.locator("canvas").first.bounding_box()
    return np.asarray(Image.open(io.BytesIO(page.screenshot(clip=box))).convert("RGB")).astype(int)


@pytest.mark.slow
@pytest.mark.skipif(CHROMIUM is None, reason="no chromium installed (apt-get install chromium)")
def test_adele_view_page_in_headless_chromium(finished_run):
    """adele-view on 127.0.0.1: the page loads, the mesh covers >= 5% of the canvas (screenshots with
    the mesh shown and hidden through its GUI checkbox), the GUI reports mesh.ply's vertex and face counts."""
    pytest.importorskip("viser")
    pw_api = pytest.importorskip("playwright.sync_api")
    import trimesh

    repo = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    env = dict(os.environ, PYTHONPATH=repo + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen([sys.executable, "-m", "adele.view.cli", finished_run, "--port", "0"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    try:
        url, lines = None, []
        t0 = time.time()
        for line in proc.stdout:
            lines.append(line)
            m = re.search(r"serving at (http://127\.0\.0\.1:\d+)", line)
            if m:
                url = m.group(1)
                break
            assert time.time() - t0 < 300, "".join(lines)
        assert url, "".join(lines)
        profile = tempfile.mkdtemp(prefix="adele-chromium-")
        with pw_api.sync_playwright() as pw:
            ctx = pw.chromium.launch_persistent_context(profile, executable_path=CHROMIUM, headless=True,
                                                        args=CHROMIUM_ARGS, viewport={"width": 1000, "height": 700})
            try:
                page = ctx.pages[0] if ctx.pages else ctx.new_page()
                page.goto(url)
                page.wait_for_selector("canvas", timeout=120_000)
                info = page.get_by_text(re.compile(r"\d+ vertices · \d+ faces"))
                info.wait_for(timeout=300_000)
                m = re.search(r"iteration (\d+) · (\d+) vertices · (\d+) faces", info.inner_text())
                ply = trimesh.load(os.path.join(finished_run, "mesh.ply"), process=False)
                assert (int(m.group(1)), int(m.group(2)), int(m.group(3))) == (60, len(ply.vertices), len(ply.faces))
                time.sleep(3)  # let the GLB decode and draw (software WebGL)
                shown = _canvas_png(page)
                page.get_by_label("Show mesh").click()
                time.sleep(3)
                hidden = _canvas_png(page)
            finally:
                ctx.close()
                shutil.rmtree(profile, ignore_errors=True)
        changed = float((np.abs(shown - hidden).max(-1) > 8).mean())
        print(f"canvas pixels changed by the mesh: {100 * changed:.1f}%")
        assert changed >= 0.05, changed
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()


@pytest.mark.slow
def test_train_viewer_updates_during_training(tmp_path, monkeypatch, capsys):
    """train.viewer=true: the URL is printed, snapshots arrive every viewer_every iterations and after
    the last, and the served mesh follows the newest one."""
    pytest.importorskip("viser")
    from tests.train.test_trainer import tiny_cfg

    from adele.data import load_scene
    from adele.train.loop import train
    from adele.view import live

    seen = {}
    real_close = live.LiveViewer.close

    def close(self):
        assert self.viewer.wait_idle(60)
        seen.update(its=self.source.iterations(), state=dict(self.viewer.state), updates=self.updates,
                    hook_s=self.hook_s, errors=list(self.viewer.errors))
        real_close(self)

    monkeypatch.setattr(live.LiveViewer, "close", close)
    cfg = tiny_cfg("train.iterations=12", "train.viewer=true", "train.viewer_every=5", "train.viewer_port=0")
    run = str(tmp_path / "run")
    scene = load_scene(cfg.data, run)
    assert train(cfg, scene, "cpu", run, progress=False, evaluate_at_end=False).status == "completed"
    assert re.search(r"viewer at http://127\.0\.0\.1:\d+", capsys.readouterr().out)
    assert seen["its"] == [5, 10, 12] and seen["updates"] == 3 and not seen["errors"]
    assert seen["state"]["iteration"] == 12 and seen["state"]["num_faces"] > 0
    assert seen["hook_s"] > 0
