"""Trainer: tiny end-to-end runs on the embedded synthetic scene (CPU), schedule, checkpoint/resume
bit-identity, failure handling (NaN loss, empty mesh, interrupt)."""

import json
import math
import os
import signal

import numpy as np
import pytest
import torch

from adele.config import load_config
from adele.train import checkpoint as ckpt
from adele.strategy import GridSchedule
from adele.train.optim import lr_factor
from adele.train.schedule import Schedule

TINY = [
    "data.synthetic_views=8", "data.synthetic_test_views=2", "data.synthetic_width=32",
    "data.synthetic_height=32", "data.synthetic_gt_points=20000",
    "model.n_levels=4", "model.log2_hashmap_size=12", "model.base_resolution=8", "model.max_resolution=64",
    "model.backend=warp",
    "grid.n_init=2500", "grid.cage_points=300", "grid.rebuild_every=10", "grid.densify=false", "grid.prune=false",
    "render.occ_resolution=16", "render.step_size=0.02", "render.rays_init=64", "render.rays_max=128",
    "render.rays_min=32", "render.target_samples=2048",
    "train.batch_images=2", "train.grad_accum=1", "train.lr_warmup=5", "train.checkpoint_every=0",
    "train.preview_every=0", "train.log_every=1", "eval.chamfer_samples=20000",
]


def tiny_cfg(*extra):
    return load_config(None, TINY + list(extra))


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from adele.data import load_scene

    cfg = tiny_cfg()
    return load_scene(cfg.data, str(tmp_path_factory.mktemp("scene")))


def _chamfer(tr, scene):
    from adele.eval.metrics import mesh_chamfer

    m = tr.extract_mesh(grad=False)
    return mesh_chamfer(m.verts.numpy(), m.faces.numpy(), scene.gt_points.numpy(), n_samples=20000)["chamfer"]


# ---------------------------------------------------------------------------------------- schedule


def test_schedule_hybrid_weights_and_ablations():
    cfg = load_config(None)
    s = Schedule(cfg)
    assert s.weights(0) == (0.5, 0.5)
    assert s.weights(1000) == (0.5, 0.5)
    assert s.weights(2000) == pytest.approx((0.75, 0.25))
    assert s.weights(3000) == (1.0, 0.0) and s.weights(4499) == (1.0, 0.0)
    cfg.render.volumetric = False
    assert s.weights(0) == (1.0, 0.0)
    cfg.render.volumetric, cfg.render.mesh = True, False
    gs = GridSchedule(cfg)
    assert s.weights(4000) == (0.0, 1.0) and not gs.densify(2000)
    cfg.render.mesh = True
    assert gs.densify(2000) and gs.densify(2200) and not gs.densify(2100) and not gs.densify(4600)
    rng = np.random.default_rng(0)
    ns = {s.offset_samples(rng) for _ in range(200)}
    assert ns == {1, 2, 3}
    cfg.render.offset_sampling = False
    assert s.offset_samples(rng) == 1
    cfg.train.lr_warmup, cfg.train.lr_final_factor = 100, 0.1
    assert lr_factor(cfg, 0) == pytest.approx(0.01) and lr_factor(cfg, 100) == pytest.approx(1.0)
    assert lr_factor(cfg, cfg.train.iterations) == pytest.approx(0.1)


def test_prune_ahead_matches_the_prune_events():
    """GridSchedule.prune_ahead(it) is True exactly when some prune(j), it <= j < iterations, fires (the
    trainer marks visibility only then), including prune_until and the pruning / mesh switches."""
    for extra in ([], ["grid.prune_until=3200"], ["grid.prune_start=100", "grid.prune_every=700"],
                  ["grid.prune=false"], ["render.mesh=false"]):
        cfg = load_config(None, ["train.iterations=4500"] + extra)
        s = GridSchedule(cfg)
        events = [j for j in range(4500) if s.prune(j)]
        got = [s.prune_ahead(i) for i in range(4500)]
        assert got == [any(j >= i for j in events) for i in range(4500)], extra
    assert GridSchedule(load_config(None)).prune_ahead(4000) and not GridSchedule(load_config(None)).prune_ahead(4001)


def test_densify_before_next_prune_matches_the_events():
    """GridSchedule.densify_before_next_prune(it): some densify(j) fires with it < j < the next prune after it
    (and before the end of training) -- when grid.prune_with_densify defers the prune of ``it``."""
    for extra in ([], ["grid.densify_until=3300"], ["grid.prune_until=3200"], ["grid.densify=false"],
                  ["grid.densify_start=100", "grid.densify_every=700", "grid.prune_every=300"]):
        cfg = load_config(None, ["train.iterations=4500"] + extra)
        s = GridSchedule(cfg)
        dens = [j for j in range(4500) if s.densify(j)]
        prunes = [j for j in range(4500) if s.prune(j)]
        for i in prunes:
            nxt = min([j for j in prunes if j > i] + [4500])
            assert s.densify_before_next_prune(i) == any(i < j < nxt for j in dens), (extra, i)
    s = GridSchedule(load_config(None))
    assert [s.densify_before_next_prune(i) for i in (2000, 2500, 3000, 3500, 4000)] == [True] * 5
    assert not GridSchedule(load_config(None, ["grid.densify_until=4100"])).densify_before_next_prune(4000)


@pytest.mark.slow
def test_prune_with_densify_defers_and_resumes(scene, tmp_path):
    """grid.prune_with_densify: a prune followed by a densify before the next prune only marks vertices,
    the densify removes them and inserts in one update (one Delaunay rebuild instead of two); the pending
    marks survive a checkpoint / resume exactly."""
    import adele.train.loop as L
    import adele.train.trainer as T

    base = ("train.iterations=8", "render.volumetric=false", "grid.densify=true", "grid.densify_start=5",
            "grid.densify_every=3", "grid.densify_until=8", "grid.prune=true", "grid.prune_every=10",
            "grid.prune_start=3", "grid.max_points=2600", "train.checkpoint_every=4")
    cfg = tiny_cfg(*base, "grid.prune_with_densify=true")
    ref = L.train(tiny_cfg(*base, "grid.prune_with_densify=false"), scene, "cpu", str(tmp_path / "ref"), progress=False,
                  evaluate_at_end=False)
    full = L.train(cfg, scene, "cpu", str(tmp_path / "a"), progress=False, evaluate_at_end=False)
    part = L.train(cfg, scene, "cpu", str(tmp_path / "b"), progress=False, max_steps=4, evaluate_at_end=False)
    st = ckpt.load_checkpoint(ckpt.latest_checkpoint(str(tmp_path / "b" / "checkpoints")))
    assert int(st["grid"]["prune_pending"].sum()) > 0  # marked at 3, not yet removed at the checkpoint of 4
    rest = L.train(cfg, scene, "cpu", str(tmp_path / "b"), resume=str(tmp_path / "b"), progress=False,
                   evaluate_at_end=False)
    assert part.iteration == 4 and rest.iteration == 8
    ha, hb, hr = (json.load(open(tmp_path / n / "history.json")) for n in ("a", "b", "ref"))
    assert ha["loss"] == hb["loss"] and ha["points"] == hb["points"]
    # the reference prunes at 3 (fewer points from iteration 3 on); the deferred run keeps them until the
    # densify of 5, and both refill to max_points there
    assert hr["points"][3] < hr["points"][2] and ha["points"][3] == ha["points"][2]
    assert ha["points"][5] == hr["points"][5] == 2600  # max_points counts the cage
    assert full.iteration == 8 and ref.iteration == 8
    # benchmarks/run_timeline.py still counts the combined update (a densify event, in the "densify #k" form)
    from benchmarks import run_timeline as rt

    log_text = (tmp_path / "a" / "train.log").read_text()
    assert "of deferred prune #1" in log_text
    _, ev = rt.parse(log_text.splitlines(True))
    assert [e[1] for e in ev].count("densify") == 1


def test_clip_vertex_grads_matches_the_compacting_median():
    """clip_vertex_grads computes the median of the nonzero row norms without compacting them (no host
    sync); it must equal the plain ``n[n > 0].median()`` form for odd and even counts, ties, all-zero and
    empty gradients, and ignore NaN rows as that form does."""
    from adele.train.optim import clip_vertex_grads

    def ref(g, factor):
        n = g.norm(dim=1)
        nz = n[n > 0]
        if nz.numel() == 0:
            return g
        return g * (factor * nz.median() / n.clamp_min(1e-30)).clamp(max=1.0)[:, None]

    gen = torch.Generator().manual_seed(1)
    for rows, zeros in ((101, 0), (100, 7), (64, 33), (10, 9), (5, 5), (1, 0)):
        g = torch.randn(rows, 3, generator=gen) * torch.rand(rows, 1, generator=gen) ** 4 * 50
        g[torch.randperm(rows, generator=gen)[:zeros]] = 0
        for factor in (1.0, 3.0):
            assert torch.equal(clip_vertex_grads(g, factor), ref(g, factor)), (rows, zeros, factor)
    g = torch.ones(6, 3)  # all norms tied
    assert torch.equal(clip_vertex_grads(g, 0.5), ref(g, 0.5))
    g = torch.randn(20, 3, generator=gen)
    g[3] = float("nan")
    got, want = clip_vertex_grads(g, 2.0), ref(g, 2.0)
    assert torch.equal(got[torch.arange(20) != 3], want[torch.arange(20) != 3])
    assert clip_vertex_grads(torch.zeros(0, 3), 2.0).shape == (0, 3)


def test_visible_faces_is_the_set_of_rasterized_ids():
    from adele.render.mesh import visible_faces

    gen = torch.Generator().manual_seed(0)
    F = 5000  # more faces than pixels: some are not hit
    ids = torch.randint(0, F + 1, (3, 40, 30), generator=gen).float()  # id + 1, 0 = background
    ids[0, :5] = 0
    got = visible_faces(ids, F)
    ref = torch.zeros(F, dtype=torch.bool)
    flat = ids.reshape(-1)
    ref[torch.unique(flat[flat > 0].long() - 1)] = True
    assert got.dtype == torch.bool and got.shape == (F,) and torch.equal(got, ref) and not got.all()
    assert not visible_faces(torch.zeros(4, 4), F).any()


# ------------------------------------------------------------------------------------- end to end


@pytest.mark.slow
def test_tiny_training_run_improves_loss_and_chamfer(scene, tmp_path):
    from adele.train.loop import train
    from adele.train.trainer import Trainer

    cfg = tiny_cfg("train.iterations=40", "train.joint_iterations=20", "train.anneal_start=0",
                   "train.anneal_end=20", "train.checkpoint_every=20", "train.preview_every=20")
    init = Trainer(cfg, scene, "cpu")
    c0 = _chamfer(init, scene)
    run = tmp_path / "run"
    res = train(cfg, scene, "cpu", str(run), progress=False)
    assert res.status == "completed" and res.iteration == 40
    h = res.metrics
    loss = json.load(open(run / "history.json"))["loss"]
    assert np.mean(loss[-5:]) < 0.7 * np.mean(loss[:5])
    assert h["chamfer"] < 0.8 * c0, (h["chamfer"], c0)
    assert h["watertight"] and h["num_faces"] > 0
    for k in ("chamfer", "accuracy", "completeness", "f_score", "psnr", "ssim", "num_points", "num_faces",
              "wall_time_s", "device"):
        assert k in json.load(open(run / "metrics.json"))
    parts = h["eval_parts_s"]  # where the evaluation time went
    main = ["extract", "albedo", "image_metrics", "previews", "chamfer", "wait"]  # the evaluating thread's
    workers = ["write_mesh", "mesh_report"]  # on worker threads meanwhile
    assert sorted(parts) == sorted(main + workers)
    assert 0 < sum(parts[k] for k in main) <= h["eval_time_s"] + 0.5e-3 * len(main)  # each rounded to 1 ms
    assert all(0 < parts[k] <= h["eval_time_s"] for k in workers)
    for f in ("config.yaml", "mesh.ply", "metrics.json", "train.log", "previews/iter_0000020.png",
              "previews/final_test.png"):
        assert (run / f).exists(), f
    # the last checkpoint and curves.png are written on the writer thread during the evaluation: both are
    # on disk when train() returns
    assert [i for i, _ in ckpt.list_checkpoints(str(run / "checkpoints"))] == [20, 40]
    assert ckpt.load_checkpoint(str(run / "checkpoints" / "ckpt_0000040.pt"))["iteration"] == 40
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        pass
    else:
        assert (run / "curves.png").stat().st_size > 0
    import trimesh

    m = trimesh.load(run / "mesh.ply", process=False)
    assert len(m.faces) == h["num_faces"] and m.visual.vertex_colors.shape[0] == len(m.vertices)
    # benchmarks/run_timeline.py reads this train.log: its progress and grid-event lines must parse
    from benchmarks import run_timeline as rt

    log_text = (run / "train.log").read_text()
    # the training thread's time in each preview (iterations 0, 20) and checkpoint (19, 39): in a long run,
    # the 500-iteration bumps
    side = [ln for ln in log_text.splitlines() if "on the training thread" in ln]
    assert sum("preview" in ln for ln in side) == 2 and sum("checkpoint" in ln for ln in side) == 2, side
    assert "after iteration 20: preview" in log_text and "after iteration 39: checkpoint" in log_text
    prog, ev = rt.parse(log_text.splitlines(True))
    its = [p[1] for p in prog]
    assert len(its) >= 10 and its == sorted(its) and its[-1] >= 39
    assert sum(1 for e in ev if e[1] in ("full", "repair")) >= 4  # the first build + every 10 iterations
    assert [e[1] for e in ev].count("preview") == 2 and [e[1] for e in ev].count("checkpoint") == 2
    rows = rt.phases(rt.windows(prog, ev), 20)
    assert rows[0]["phase"].startswith("hybrid") and rows[-1]["phase"] == "mesh only"
    assert sum(r["iterations"] for r in rows) == its[-1] - its[0]


def _params(tr):
    out = {k: v.detach().clone() for k, v in tr.fields.state_dict().items()}
    out["points"] = tr.grid.points.detach().clone()
    out["tets"] = tr.grid.tets.clone()
    return out


@pytest.mark.slow
def test_resume_is_bit_identical(scene, tmp_path):
    from adele.train.loop import train
    from adele.train.trainer import Trainer

    extra = ["train.iterations=8", "train.joint_iterations=5", "train.anneal_start=0", "train.anneal_end=5",
             "grid.rebuild_every=3", "grid.densify=true", "grid.densify_start=4", "grid.densify_every=100",
             "grid.densify_fraction=0.05", "train.deterministic=true"]
    cfg = tiny_cfg(*extra)
    full = train(cfg, scene, "cpu", str(tmp_path / "a"), progress=False, evaluate_at_end=False)
    assert full.iteration == 8
    cfg_b = tiny_cfg(*extra)
    part = train(cfg_b, scene, "cpu", str(tmp_path / "b"), progress=False, max_steps=4, evaluate_at_end=False)
    assert part.iteration == 4
    rest = train(cfg_b, scene, "cpu", str(tmp_path / "b"), resume=str(tmp_path / "b"), progress=False,
                 evaluate_at_end=False)
    assert rest.iteration == 8
    ta = Trainer(cfg, scene, "cpu", build_grid=False)
    ta.load_state_dict(ckpt.load_checkpoint(str(tmp_path / "a" / "checkpoints")))
    tb = Trainer(cfg, scene, "cpu", build_grid=False)
    tb.load_state_dict(ckpt.load_checkpoint(str(tmp_path / "b" / "checkpoints")))
    pa, pb = _params(ta), _params(tb)
    assert pa.keys() == pb.keys()
    for k in pa:
        assert torch.equal(pa[k], pb[k]), k
    assert ta.grid.num_points > 2500 + 300  # the densify event happened inside the window
    ha = json.load(open(tmp_path / "a" / "history.json"))
    hb = json.load(open(tmp_path / "b" / "history.json"))
    assert ha["loss"] == hb["loss"]


def test_nan_loss_stops_with_last_good_checkpoint(scene, tmp_path, monkeypatch):
    import adele.train.loop as L
    import adele.train.trainer as T

    cfg = tiny_cfg("train.iterations=10", "render.volumetric=false", "train.checkpoint_every=2")
    import adele.train.losses as losses

    real = losses.photo_l1
    calls = {"n": 0}

    def bad(pred, gt, weight=None):
        calls["n"] += 1
        v = real(pred, gt, weight)
        return v * float("nan") if calls["n"] == 4 else v

    monkeypatch.setattr(losses, "photo_l1", bad)
    with pytest.raises(T.NonFiniteLossError, match="ckpt_0000002.pt"):
        L.train(cfg, scene, "cpu", str(tmp_path / "r"), progress=False)
    cks = ckpt.list_checkpoints(str(tmp_path / "r" / "checkpoints"))
    assert [i for i, _ in cks] == [2]
    st = ckpt.load_checkpoint(cks[-1][1])
    assert all(torch.isfinite(v).all() for v in st["fields"].values() if v.is_floating_point())
    assert not (tmp_path / "r" / "mesh.ply").exists()


def test_empty_mesh_fails_clearly_without_volumetric_branch(scene):
    from adele.render.mesh import EmptyMeshError
    from adele.train.trainer import Trainer

    # a sphere of radius 0.001 contains no grid vertex: the SDF is positive everywhere
    cfg = tiny_cfg("model.sphere_radius=0.001", "render.volumetric=false")
    tr = Trainer(cfg, scene, "cpu")
    with pytest.raises(EmptyMeshError, match="empty mesh"):
        tr.step()
    cfg = tiny_cfg("model.sphere_radius=0.001")  # hybrid: the volumetric branch carries on
    tr = Trainer(cfg, scene, "cpu")
    st = tr.step()
    assert st["faces"] == 0 and math.isfinite(st["loss"])


def test_interrupt_writes_a_valid_checkpoint(scene, tmp_path, monkeypatch):
    import adele.train.loop as L
    import adele.train.trainer as T

    cfg = tiny_cfg("train.iterations=20", "render.volumetric=false")
    real_step = T.Trainer.step

    def step(self):
        out = real_step(self)
        if self.iteration == 3:
            os.kill(os.getpid(), signal.SIGINT)  # handled by the trainer's guard: stop after this step
        return out

    monkeypatch.setattr(T.Trainer, "step", step)
    res = L.train(cfg, scene, "cpu", str(tmp_path / "r"), progress=False)
    assert res.status == "interrupted" and res.iteration == 3
    cks = ckpt.list_checkpoints(str(tmp_path / "r" / "checkpoints"))
    assert cks[-1][0] == 3
    st = ckpt.load_checkpoint(cks[-1][1])
    assert st["iteration"] == 3
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_time_limit_stops_with_checkpoint_and_resumes(scene, tmp_path, monkeypatch):
    """train(max_time_s=...) (adele-train --max-minutes): stops once the time is used, writes a
    checkpoint, and --resume continues from it to the end."""
    import adele.train.loop as L
    import adele.train.trainer as T

    cfg = tiny_cfg("train.iterations=6", "render.volumetric=false")
    clock = {"t": 0.0}
    real = T.time.perf_counter

    def fake():  # every call advances 1 s: the 3.5 s limit is hit after a few steps
        clock["t"] += 1.0
        return clock["t"]

    monkeypatch.setattr(T.time, "perf_counter", fake)
    res = L.train(cfg, scene, "cpu", str(tmp_path / "r"), progress=False, max_time_s=3.5)
    monkeypatch.setattr(T.time, "perf_counter", real)
    assert res.status == "interrupted" and 1 <= res.iteration < 6
    cks = ckpt.list_checkpoints(str(tmp_path / "r" / "checkpoints"))
    assert cks[-1][0] == res.iteration
    rest = L.train(cfg, scene, "cpu", str(tmp_path / "r"), resume=str(tmp_path / "r"), progress=False)
    assert rest.status == "completed" and rest.iteration == 6
    # metrics.json: peak memory of the whole run = the max over both processes' parts
    parts = rest.metrics["peak_memory_parts"]
    assert [(p["from_iteration"], p["to_iteration"]) for p in parts] == [(0, res.iteration), (res.iteration, 6)]
    assert rest.metrics["peak_memory"]["process_peak_rss_mb"] == max(p["process_peak_rss_mb"] for p in parts) > 0
    with pytest.raises(ValueError, match="single-process"):
        L.train(cfg, scene, "cpu", None, progress=False, max_time_s=1.0, dist=type("D", (), {"enabled": True})())


def test_wall_time_counts_every_process_setup(scene, tmp_path, monkeypatch):
    """metrics wall_time_s of a resumed run = every process's setup + training, plus the eval: the
    first process's setup (trainer build, first triangulation) is carried in the checkpoint."""
    import adele.train.loop as L
    import adele.train.trainer as T

    cfg = tiny_cfg("train.iterations=4", "render.volumetric=false")
    offset = {"s": 0.0}
    real = T.time.perf_counter
    monkeypatch.setattr(T.time, "perf_counter", lambda: real() + offset["s"])
    init = T.Trainer.__init__

    def slow_init(self, *a, **k):  # the first process's setup "takes" 100 s more
        init(self, *a, **k)
        offset["s"] += 100.0

    monkeypatch.setattr(T.Trainer, "__init__", slow_init)
    first = L.train(cfg, scene, "cpu", str(tmp_path / "w"), progress=False, max_steps=2)
    assert first.status == "completed" and first.iteration == 2
    monkeypatch.setattr(T.Trainer, "__init__", init)
    rest = L.train(cfg, scene, "cpu", str(tmp_path / "w"), resume=str(tmp_path / "w"), progress=False)
    m = rest.metrics
    assert rest.iteration == 4 and m["setup_time_s"] >= 100.0
    assert m["train_time_s"] < 100.0  # the slow setup is not loop time
    assert m["wall_time_s"] >= m["setup_time_s"] + m["train_time_s"] + m["eval_time_s"] - 1e-6


@pytest.mark.slow
def test_fused_adamw_trains_like_foreach_through_densify_and_resume(scene, tmp_path, monkeypatch):
    """On CUDA the trainer uses torch's fused AdamW. Forced on here (the CPU has the kernel too): the grid's
    optimiser-state remapping at densify/prune, checkpoints and resume work with its state -- a fused run
    resumed at iteration 5 repeats the uninterrupted fused run exactly -- and through the first densify and
    prune the fused run follows the foreach one to float rounding. Later the two runs part: a rounding-level
    difference in the SDF flips the sign of a grid vertex near the surface, marching tets then emits other
    triangles and the visibility for the next prune changes (at 36c70ab: losses equal to 1e-6 for 5 steps,
    then 0.02% apart at step 5 and 0.7% at step 7; 17619 against 17634 points after the second prune), so
    they are not compared there."""
    import adele.train.loop as L
    import adele.train.trainer as T

    cfg = tiny_cfg("train.iterations=8", "render.volumetric=false", "grid.densify=true", "grid.densify_start=2",
                   "grid.densify_every=3", "grid.densify_until=8", "grid.prune=true", "grid.prune_every=4",
                   "grid.prune_start=3", "train.checkpoint_every=4")
    L.train(cfg, scene, "cpu", str(tmp_path / "a"), progress=False, evaluate_at_end=False)
    real = T.build_optimizer
    monkeypatch.setattr(T, "build_optimizer", lambda c, f, g: real(c, f, g, fused=True))
    L.train(cfg, scene, "cpu", str(tmp_path / "f"), progress=False, evaluate_at_end=False)
    part = L.train(cfg, scene, "cpu", str(tmp_path / "b"), progress=False, max_steps=5, evaluate_at_end=False)
    rest = L.train(cfg, scene, "cpu", str(tmp_path / "b"), resume=str(tmp_path / "b"), progress=False,
                   evaluate_at_end=False)
    assert part.iteration == 5 and rest.status == "completed" and rest.iteration == 8
    st = ckpt.load_checkpoint(ckpt.latest_checkpoint(str(tmp_path / "b" / "checkpoints")))
    assert any(g.get("fused") for g in st["optimizer"]["param_groups"])
    la, lf, lb = (json.load(open(tmp_path / n / "history.json")) for n in ("a", "f", "b"))
    assert lb["loss"] == lf["loss"] and lb["points"] == lf["points"]  # resume with fused state: exact
    assert la["points"][:5] == lf["points"][:5] and la["points"][0] != la["points"][4]  # densify / prune ran
    np.testing.assert_allclose(lf["loss"][:5], la["loss"][:5], rtol=1e-5)


def test_atomic_checkpoint_write_never_leaves_a_partial_file(tmp_path, monkeypatch):
    d = str(tmp_path)
    ckpt.save_checkpoint(d, 5, {"x": torch.ones(3)})
    real = torch.save

    def boom(obj, f, *a, **k):
        f.write(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", boom)
    with pytest.raises(OSError):
        ckpt.save_checkpoint(d, 10, {"x": torch.zeros(3)})
    monkeypatch.setattr(torch, "save", real)
    assert [i for i, _ in ckpt.list_checkpoints(d)] == [5]
    assert os.listdir(d) == ["ckpt_0000005.pt"]
    assert torch.equal(ckpt.load_checkpoint(d)["x"], torch.ones(3))
    with open(os.path.join(d, "ckpt_0000007.pt"), "wb") as f:
        f.write(b"garbage")
    with pytest.raises(ckpt.CorruptCheckpointError, match="ckpt_0000007.pt"):
        ckpt.load_checkpoint(os.path.join(d, "ckpt_0000007.pt"))
    found = ckpt.find_checkpoint(d)  # a directory: the newest readable checkpoint, the damaged one reported
    assert found.iteration == 5 and [os.path.basename(p) for p, _ in found.skipped] == ["ckpt_0000007.pt"]
    assert torch.equal(ckpt.load_checkpoint(d)["x"], torch.ones(3))


def test_random_background_recomposites_gt(scene):
    from adele.train.trainer import Trainer

    cfg = tiny_cfg("data.background=random")
    scene.meta["background_mode"] = "random"
    try:
        tr = Trainer(cfg, scene, "cpu")
        assert tr.random_bg
        b = tr.volumetric.rays.sample(4096)
        m = b["mask"][:, None]
        # empty pixels show exactly the random colour, object pixels are unchanged
        assert torch.allclose(b["rgb"][(m[:, 0] == 0)], b["bg_color"][(m[:, 0] == 0)], atol=1e-6)
        assert b["bg_color"].std() > 0.2  # really random, not the white of the stored images
        st = tr.step()
        assert math.isfinite(st["loss"])
    finally:
        scene.meta["background_mode"] = "white"


# ---------------------------------------------------------------------------------------- profiler


@pytest.mark.slow
def test_profile_reports_stages_ops_and_free_step_time(scene, capsys):
    """adele-profile's report: the stage table sums to about the step, the torch.profiler op table
    (``top``) and the timer-free step time (``free_steps``) are present; bad arguments are refused."""
    from adele.train import profile as prof

    cfg = tiny_cfg()
    rep = prof.profile(cfg, scene, "cpu", steps=2, warmup=1, top=5, free_steps=2)
    assert rep["steps"] == 2 and rep["start_iteration"] == 1
    for stage in ("sdf_grid", "marching_tets", "rasterize", "backward", "optimizer"):
        assert stage in rep["stages_ms"], stage
    assert 0 < rep["stages_ms"]["backward"] < rep["step_ms"]
    assert "step (wall)" in rep["table"] and "backward" in rep["table"]
    assert isinstance(rep["ops"], str) and "Self CPU" in rep["ops"]
    assert rep["free_steps"] == 2 and rep["step_ms_free"] > 0
    rep2 = prof.profile(cfg, scene, "cpu", steps=1, warmup=0)
    assert rep2["ops"] is None and rep2["step_ms_free"] is None
    # --train K: K real steps, then the fast-forward to --at (the window starts there)
    from adele.train.trainer import Trainer

    seen, real = [], Trainer.step
    Trainer.step = lambda self: seen.append(self.iteration) or real(self)
    try:
        rep3 = prof.profile(cfg, scene, "cpu", steps=1, warmup=1, at=7, train_steps=2)
    finally:
        Trainer.step = real
    assert seen == [0, 1, 7, 8] and rep3["start_iteration"] == 8
    assert prof.main(["--steps", "0"] + TINY) == 2
    assert "--steps must be" in capsys.readouterr().err


def test_profile_from_a_checkpoint(scene, tmp_path):
    """adele-profile --checkpoint: the window starts from the saved state --
    its iteration and grid -- not from a fresh initialisation."""
    from adele.train import profile as prof
    from adele.train.trainer import Trainer

    cfg = tiny_cfg()
    tr = Trainer(cfg, scene, "cpu", run_dir=str(tmp_path))
    for _ in range(3):
        tr.step()
    path = tr.save()
    rep = prof.profile(cfg, scene, "cpu", steps=1, warmup=1, checkpoint=path)
    assert rep["start_iteration"] == 4 and rep["points"] == tr.grid.num_points


@pytest.mark.parametrize("extra", [[], ["model.embedding_dim=4"],
                                   ["model.appearance=unisdf", "model.embedding_dim=4"]])
def test_shade_pixels_matches_per_sample_shading(extra):
    """Fields.shade_pixels (per-pixel direction encodings) gives the colours of Fields.shade on the
    expanded samples, with and without per-image embeddings and for the UniSDF appearance."""
    from adele.model.assembly import AdeleFields

    torch.manual_seed(0)
    fields = AdeleFields(tiny_cfg(*extra), num_images=3)
    P, N = 50, 3
    x = (torch.rand(P, N, 3) - 0.5)
    d = torch.nn.functional.normalize(torch.randn(P, 3), dim=-1)
    n = torch.nn.functional.normalize(torch.randn(P, 3), dim=-1)
    emb = fields.embeddings(torch.tensor([0, 2, 1, 0] * 12 + [1, 2])) if fields.embeddings is not None else None
    got = fields.shade_pixels(x, d, n, emb)
    ex = (lambda t: t[:, None].expand(P, N, t.shape[-1]).reshape(P * N, -1))
    ref = fields.shade(x.reshape(-1, 3), ex(d), ex(n), None if emb is None else ex(emb)).reshape(P, N, 3)
    assert got.shape == (P, N, 3)
    assert torch.allclose(got, ref, atol=2e-6, rtol=0)
    empty = fields.shade_pixels(x[:0], d[:0], n[:0], None if emb is None else emb[:0])  # no covered pixel
    assert empty.shape == (0, N, 3)


def test_shade_precision_bfloat16_is_close_and_trains():
    """model.shade_precision=bfloat16: the same fields shade within bf16 rounding of float32, the result
    is float32, and gradients reach the hash table and the colour MLP in float32; bad values are refused."""
    from adele.model.assembly import AdeleFields

    torch.manual_seed(0)
    f32 = AdeleFields(tiny_cfg())
    with torch.no_grad():  # the geometric init zeroes the hash-feature columns (no table gradient at init)
        f32.sdf_net.layers[0].weight_v.normal_()
        f32.sdf_net.encoding.table.uniform_(-0.5, 0.5)
    bf = AdeleFields(tiny_cfg("model.shade_precision=bfloat16"))
    bf.load_state_dict(f32.state_dict())
    P, N = 64, 2
    x = torch.rand(P, N, 3) - 0.5
    d = torch.nn.functional.normalize(torch.randn(P, 3), dim=-1)
    n = torch.nn.functional.normalize(torch.randn(P, 3), dim=-1)
    ref = f32.shade_pixels(x, d, n)
    got = bf.shade_pixels(x, d, n)
    assert got.dtype == torch.float32 and got.shape == (P, N, 3)
    err = float((got - ref).detach().abs().max())
    assert 0 < err < 2e-2, err  # differs (it is bf16), but only by rounding
    got.sum().backward()
    params = [p for p in bf.parameters() if p.grad is not None]
    assert params and all(p.grad.dtype == torch.float32 for p in params)
    assert bf.sdf_net.encoding.table.grad.abs().max() > 0
    with pytest.raises(ValueError, match="shade_precision"):
        AdeleFields(tiny_cfg("model.shade_precision=half"))


def test_hashgrid_regather_gives_the_same_shading_gradients():
    """model.hashgrid_regather=true reaches the Warp hash grid: the mesh-branch shading and its
    gradients (positions, table, MLPs) are the same as with the stored d(features)/dx, bit for bit
    on the CPU (serial atomics)."""
    from adele.model.assembly import AdeleFields

    res = []
    for v in ("false", "true"):
        torch.manual_seed(0)
        f = AdeleFields(tiny_cfg("model.backend=warp", f"model.hashgrid_regather={v}"))
        assert f.sdf_net.encoding.warp_regather is (v == "true")
        with torch.no_grad():
            f.sdf_net.layers[0].weight_v.normal_()
            f.sdf_net.encoding.table.uniform_(-0.5, 0.5)
        x = (torch.rand(40, 3, 3) - 0.5).requires_grad_()
        d = torch.nn.functional.normalize(torch.randn(40, 3), dim=-1)
        n = torch.nn.functional.normalize(torch.randn(40, 3), dim=-1)
        f.shade_pixels(x, d, n).square().sum().backward()
        res.append([x.grad] + [p.grad for p in f.parameters() if p.grad is not None])
    assert len(res[0]) == len(res[1]) > 3 and res[0][0].abs().max() > 0
    assert all(torch.equal(a, b) for a, b in zip(*res))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_resume_on_cuda(scene, tmp_path):
    """A CUDA run resumes: the checkpoint is loaded with map_location=cuda, which moves the RNG states
    (CPU ByteTensors) to the GPU; they are moved back before use (this failed on an H100 once)."""
    from adele.train.loop import train

    cfg = tiny_cfg("train.iterations=4", "grid.rebuild_every=2")
    part = train(cfg, scene, "cuda", str(tmp_path / "r"), progress=False, max_steps=2, evaluate_at_end=False)
    assert part.iteration == 2
    rest = train(cfg, scene, "cuda", str(tmp_path / "r"), resume=str(tmp_path / "r"), progress=False,
                 evaluate_at_end=False)
    assert rest.status == "completed" and rest.iteration == 4


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_tf32_flag_on_cuda(scene):
    """train.tf32 sets torch's TF32 matmul flag for a CUDA trainer, and a trainer without it clears it
    again (the flag is process-wide); a step runs with it on."""
    from adele.train.trainer import Trainer

    old = torch.backends.cuda.matmul.allow_tf32
    try:
        tr = Trainer(tiny_cfg("train.tf32=true"), scene, "cuda")
        assert torch.backends.cuda.matmul.allow_tf32
        assert math.isfinite(tr.step()["loss"])
        Trainer(tiny_cfg(), scene, "cuda")
        assert not torch.backends.cuda.matmul.allow_tf32
    finally:
        torch.backends.cuda.matmul.allow_tf32 = old


def test_shade_checkpoint_gives_the_same_step(scene, monkeypatch):
    """render.shade_checkpoint=true (shading recomputed in the backward pass) trains like the default:
    after two steps every parameter and the grid agree."""
    import torch.utils.checkpoint as tuc

    from adele.train.trainer import Trainer

    calls = []
    real = tuc.checkpoint
    monkeypatch.setattr(tuc, "checkpoint", lambda *a, **k: calls.append(1) or real(*a, **k))
    out = []
    for flag in ("false", "true"):
        torch.manual_seed(0)
        tr = Trainer(tiny_cfg("train.deterministic=true", "render.volumetric=false",
                              f"render.shade_checkpoint={flag}"), scene, "cpu")
        losses = [tr.step()["loss"] for _ in range(2)]
        out.append((losses, _params(tr)))
    (la, pa), (lb, pb) = out
    assert len(calls) >= 2  # the second trainer shaded through checkpoint (once per micro-batch)
    assert la == pytest.approx(lb, rel=1e-5, abs=1e-7)
    for k in pa:
        assert torch.allclose(pa[k].double(), pb[k].double(), rtol=1e-5, atol=1e-6), k


@pytest.mark.parametrize("device", ["cpu"] + (["cuda"] if torch.cuda.is_available() else []))
def test_shade_budget_same_step_fewer_stored_activations(scene, monkeypatch, device):
    """render.shade_budget: a step covering more offset samples than the budget stores only the budget's
    shading activations (the excess is checkpointed), trains like the default, and keeps fewer bytes
    for the backward pass (CUDA too: the recomputation re-runs the Warp hash grid inside the backward)."""
    import torch.utils.checkpoint as tuc

    from adele.train.trainer import Trainer

    calls = []
    real = tuc.checkpoint
    monkeypatch.setattr(tuc, "checkpoint", lambda *a, **k: calls.append(1) or real(*a, **k))
    out, saved = [], []
    for budget in (0, 200):
        torch.manual_seed(0)
        tr = Trainer(tiny_cfg("train.deterministic=true", "render.volumetric=false",
                              f"render.shade_budget={budget}"), scene, device)
        nbytes = []
        with torch.autograd.graph.saved_tensors_hooks(
                lambda t: nbytes.append(t.numel() * t.element_size()) or t, lambda t: t):
            losses = [tr.step()["loss"] for _ in range(2)]
        out.append((losses, _params(tr)))
        saved.append(sum(nbytes))
    (la, pa), (lb, pb) = out
    assert len(calls) >= 2  # the budgeted trainer checkpointed the excess (once per micro-batch)
    assert saved[1] < 0.7 * saved[0]
    tol = dict(rel=1e-5, abs=1e-7) if device == "cpu" else dict(rel=1e-4, abs=1e-6)  # CUDA: float atomics
    assert la == pytest.approx(lb, **tol)
    for k in pa:
        rt, at = (1e-5, 1e-6) if device == "cpu" else (1e-3, 1e-5)
        assert torch.allclose(pa[k].double().cpu(), pb[k].double().cpu(), rtol=rt, atol=at), k


def test_cull_backfaces_gives_the_same_step(scene, monkeypatch):
    """Training renders cull back faces when every camera is outside the grid (the trainer decides:
    ``Trainer.cull_backfaces``); that trains exactly like not culling: the cameras are outside the closed
    marching-tets mesh, so no back face was ever visible."""
    import adele.render.mesh as R
    from adele.train.trainer import Trainer

    culls, real = [], R.rasterize
    monkeypatch.setattr(R, "rasterize", lambda *a, cull=0, **k: culls.append(cull) or real(*a, cull=cull, **k))
    out = []
    for flag in (False, True):
        torch.manual_seed(0)
        tr = Trainer(tiny_cfg("train.deterministic=true"), scene, "cpu")
        assert tr.cull_backfaces  # the demo cameras are outside the grid
        tr.cull_backfaces = flag
        losses = [tr.step()["loss"] for _ in range(2)]
        out.append((losses, _params(tr)))
    (la, pa), (lb, pb) = out
    assert 0 in culls and 1 in culls  # the flag reached the rasterizer
    assert la == lb
    for k in pa:
        assert torch.equal(pa[k], pb[k]), k


def test_no_culling_with_a_camera_inside_the_grid(scene):
    """A camera inside the grid's hull (large scenes) may see back faces: the trainer does not cull then."""
    from adele.train.trainer import Trainer

    tr = Trainer(tiny_cfg(), scene, "cpu")
    c = scene.train.cameras.centers[:2].clone()
    assert bool(tr.grid.outside_hull(c).all())
    c[1] = torch.tensor([0.1, 0.0, 0.0])
    assert tr.grid.outside_hull(c).tolist() == [True, False]


def test_shade_rows_checkpointed_empty_batch():
    """render_mesh with shade_checkpoint (stored = 0) and no covered pixel: the shader runs once on the
    empty batch instead of concatenating zero chunks."""
    from adele.render.mesh import _shade_rows

    calls = []

    def fn(x):
        calls.append(x.shape[0])
        return x * 2

    x = torch.zeros(0, 3, 3, requires_grad=True)
    out = _shade_rows(fn, [x], 0, 3, 0, 0)
    assert out.shape == (0, 3, 3) and calls == [0]
    y = torch.ones(5, 3, 3, requires_grad=True)
    out = _shade_rows(fn, [y], 5, 3, 6, 3)  # 1 stored row, the other 4 in checkpointed chunks of 2 rows
    assert torch.equal(out, y * 2) and calls[1:3] == [1, 2]


def test_started_volumetric_march_gives_the_same_loss(scene):
    """Trainer.volumetric_start (the rays, jitter and queued march that the hybrid step starts early) followed
    by volumetric_loss(started=...) computes what volumetric_loss does by itself from the same RNG state; and
    training with the option on runs through the hybrid phase."""
    from adele.train.trainer import Trainer

    tr = Trainer(tiny_cfg("train.deterministic=true"), scene, "cpu")
    tr.occ.update(tr.fields.sdf_net, tr.fields.variance, 0, generator=tr.gen)
    state = tr.gen.get_state()
    nrays = tr.ray_batch.num_rays
    plain, pout = tr.volumetric.loss(0)
    tr.gen.set_state(state)
    tr.ray_batch.num_rays = nrays
    st = tr.volumetric.start()
    started, sout = tr.volumetric.loss(0, started=st)
    assert pout["num_samples"] == sout["num_samples"] > 0
    for k in ("loss", "photo", "mask", "eikonal"):
        assert torch.equal(plain[k], started[k]), k
    tr2 = Trainer(tiny_cfg(), scene, "cpu")
    stats = [tr2.step() for _ in range(3)]
    assert stats[-1]["lambda_vol"] > 0 and all(math.isfinite(s["loss"]) for s in stats)
