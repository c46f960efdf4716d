"""Benchmark tools that report figures: benchmarks/run_timeline.py (a run's time split from its train.log)
and benchmarks/bench_shading_mlp.py (the per-sample MLPs in plain torch)."""
import pytest

from benchmarks import run_timeline as rt


def _progress(sec, it, points, lam_vol, train_s):
    return (f"2026-12-13 05:00:{sec:06.3f}".replace(".", ",") + f" INFO adele_progress: it {it} loss 0.1 psnr 30.00 "
            f"points {points} faces 10 lambda_mesh 0.500 lambda_vol {lam_vol:.3f} sigma 1.0 inv_s 1.0 "
            f"time {train_s:.1f}s gpu_peak 1.00GiB\n")


def test_events_phases_and_bumps():
    """run_timeline: grid events land in the logging window whose timestamps enclose them, the phases split
    at the volumetric weight and the first densification, and the 500-iteration bump is the excess of the
    windows that follow a preview iteration."""
    lines = [
        _progress(0.0, 0, 1000, 0.5, 0.0),
        _progress(10.0, 500, 1000, 0.5, 10.0),
        "2026-12-13 05:00:12,000 INFO adele.tetgrid: tetgrid rebuild #2 (sync, warp, repair): 1000 points (10 cage)"
        " -> 6000 tets in 0.500 s (repair 0.490 s)\n",
        _progress(22.0, 1000, 1000, 0.5, 22.0),  # window [500, 1000): 12 s, 0.5 s of it the repair
        "2026-12-13 05:00:23,000 INFO adele.tetgrid: tetgrid densify #1: +500 points (1000 -> 1500; 10 of 20 tets "
        "had weight) in 0.250 s\n",
        "2026-12-13 05:00:24,000 INFO adele.tetgrid: tetgrid rebuild #3 (sync, warp, full): 1500 points (10 cage)"
        " -> 9000 tets in 1.000 s (triangulate 0.990 s)\n",
        _progress(35.0, 1500, 1500, 0.0, 35.0),
        _progress(45.0, 2000, 1500, 0.0, 45.0),
    ]
    prog, ev = rt.parse(lines)
    assert [p[1] for p in prog] == [0, 500, 1000, 1500, 2000]
    assert [(e[1], e[2]) for e in ev] == [("repair", 0.5), ("densify", 0.25), ("full", 1.0)]
    ws = rt.windows(prog, ev)
    assert [w["repair"] for w in ws] == [0, 0.5, 0, 0] and ws[2]["full"] == 1.0 and ws[2]["densify"] == 0.25
    assert ws[1]["other"] == pytest.approx(11.5) and ws[2]["other"] == pytest.approx(11.75)
    rows = rt.phases(ws, every=500)
    assert [r["phase"] for r in rows] == ["hybrid, 1000 initial points", "mesh only"]
    # hybrid: windows [0,500) 10 s and [500,1000) 11.5 s of other; median 10.75 s per 500 iterations; only the
    # window that begins at iteration 500 (after its previews) counts as a bump: 11.5 - 10.75
    assert rows[0]["iterations"] == 1000 and rows[0]["bump_s"] == pytest.approx(0.75)
    assert rows[1]["full_s"] == 1.0 and rows[1]["iterations"] == 1000 and rows[1]["wall_s"] == pytest.approx(23.0)


def test_preview_and_checkpoint_lines():
    """The trainer's ``after iteration N: ... on the training thread`` lines are events of their window: they
    leave ``other`` and the bump, and show up per phase (one line may name both kinds)."""
    lines = [
        _progress(0.0, 0, 1000, 0.5, 0.0),
        "2026-12-13 05:00:09,000 INFO adele.train: after iteration 499: checkpoint 0.40 s on the training thread\n",
        _progress(10.0, 500, 1000, 0.5, 10.0),
        "2026-12-13 05:00:11,000 INFO adele.train: after iteration 500: preview 1.25 s on the training thread\n",
        _progress(22.0, 1000, 1000, 0.5, 22.0),
        "2026-12-13 05:00:23,000 INFO adele.train: after iteration 1000: preview 0.50 s, checkpoint 0.25 s on the "
        "training thread\n",
        _progress(32.0, 1500, 1000, 0.5, 32.0),
    ]
    prog, ev = rt.parse(lines)
    assert [(e[1], e[2]) for e in ev] == [("checkpoint", 0.4), ("preview", 1.25), ("preview", 0.5),
                                          ("checkpoint", 0.25)]
    ws = rt.windows(prog, ev)
    assert [w["preview"] for w in ws] == [0, 1.25, 0.5] and [w["checkpoint"] for w in ws] == [0.4, 0, 0.25]
    assert [w["other"] for w in ws] == pytest.approx([9.6, 10.75, 9.25])
    (row,) = rt.phases(ws, every=500)
    assert row["preview_s"] == pytest.approx(1.75) and row["checkpoint_s"] == pytest.approx(0.65)
    # median other 9.6 s per 500 iterations; bumps: windows from 500 and 1000: 1.15 + (-0.35)
    assert row["bump_s"] == pytest.approx(0.8)


def test_bench_shading_mlp_runs_on_cpu(capsys):
    """benchmarks/bench_shading_mlp.py (pure torch, meant for a GPU machine before Warp is installed) runs
    and reports both MLPs with their layer shapes and the fused-kernel I/O bytes."""
    import json

    from benchmarks import bench_shading_mlp as bs

    bs.main(["--device", "cpu", "--samples", "512", "--repeat", "2", "--tf32", "off"])
    recs = [json.loads(ln) for ln in capsys.readouterr().out.splitlines()]
    assert [r["net"] for r in recs] == ["sdf_mlp", "color_mlp"]
    assert recs[0]["dims"] == [35, 64, 16] and recs[1]["dims"] == [47, 64, 64, 3]
    assert all(r["ms"] > 0 and r["samples"] == 512 for r in recs)
    assert recs[1]["bytes_io"] == 2 * 4 * 512 * (47 + 3)


def test_diag_gpu_idle_charges_gaps_to_the_launching_stage():
    """diag_gpu_idle.analyse_trace: device busy time is the union of kernel intervals in the window; each idle
    gap goes to the stage and op whose host code launched the kernel that ends it (by correlation id); host
    waits are grouped by the stage and op around them; nested ranges resolve to the innermost."""
    from benchmarks.diag import diag_gpu_idle as dg

    def x(name, cat, ts, dur, tid=1, **args):
        return {"ph": "X", "name": name, "cat": cat, "ts": ts, "dur": dur, "tid": tid, "args": args}

    ev = [
        x("diag_window", "user_annotation", 0, 1000),
        x("color_mlp", "user_annotation", 0, 400),
        x("backward", "user_annotation", 500, 500),
        x("aten::mm", "cpu_op", 10, 20),
        x("cudaLaunchKernel", "cuda_runtime", 15, 5, correlation=1),
        x("aten::nonzero", "cpu_op", 100, 250),
        x("aten::_local_scalar_dense", "cpu_op", 110, 200),  # nested in nonzero: the innermost wins
        x("cudaStreamSynchronize", "cuda_runtime", 120, 150),
        x("aten::mm", "cpu_op", 600, 30, tid=2),  # backward thread
        x("cudaLaunchKernel", "cuda_runtime", 610, 5, tid=2, correlation=2),
        x("gemm", "kernel", 20, 100, tid=7, correlation=1),  # busy [20, 120)
        x("gemm", "kernel", 100, 60, tid=7, correlation=3),  # overlaps: busy [20, 160)
        x("gemm_bwd", "kernel", 700, 100, tid=7, correlation=2),  # busy [700, 800)
    ]
    rep = dg.analyse_trace(ev, steps=2)
    assert rep["wall_ms"] == pytest.approx(0.5)
    assert rep["gpu_busy_ms"] == pytest.approx(0.240 / 2)  # (140 + 100) us over 2 steps
    assert rep["gpu_idle_ms"] == pytest.approx((1000 - 240) / 1e3 / 2)
    # gaps: [0, 20) -> launched in color_mlp by aten::mm; [160, 700) -> backward / aten::mm on thread 2;
    # the tail [800, 1000) has no launch
    assert rep["idle_by_stage"]["color_mlp"] == pytest.approx(0.020 / 2)
    assert rep["idle_by_stage"]["backward"] == pytest.approx(0.540 / 2)
    assert rep["idle_by_stage"]["(after the last device op)"] == pytest.approx(0.200 / 2)
    assert rep["idle_by_op"]["aten::mm"] == pytest.approx(0.560 / 2)
    assert rep["host_waits"] == [{"where": "color_mlp | aten::_local_scalar_dense | cudaStreamSynchronize",
                                  "per_step": 0.5, "ms": pytest.approx(0.075)}]
    assert list(rep["top_kernels"]) == ["gemm", "gemm_bwd"]
    assert rep["host_api"]["cudaLaunchKernel"] == {"per_step": 1.0, "ms": pytest.approx(0.005)}
    assert rep["host_api"]["cudaStreamSynchronize"]["per_step"] == 0.5 and rep["host_ops_per_step"] == 2.0


def test_innermost_interval_sweep():
    from benchmarks.diag import diag_gpu_idle as dg

    iv = [(0, 100, "a"), (10, 20, "b"), (30, 60, "c"), (40, 50, "d"), (200, 300, "e")]
    assert dg.innermost(iv, [5, 15, 25, 45, 55, 150, 250, 400]) == ["a", "b", "a", "d", "c", "(none)", "e", "(none)"]


@pytest.mark.slow
def test_diag_hashgrid_overhead_reports_every_variant_on_cpu(capsys):
    """benchmarks/diag/diag_hashgrid_overhead.py (it calls the Warp hash grid's private launch functions, so it
    breaks if they change) prints one line per step variant, and with --configs one per kernel variant,
    restoring the default kernel config afterwards; an unknown config key is refused by name."""
    import json

    from benchmarks.diag import diag_hashgrid_overhead as dh

    from adele.ops import tuning

    before = dict(tuning.HASHGRID["cpu"])
    dh.main(["--device", "cpu", "--sizes", "64", "--repeat", "1"])
    recs = [json.loads(ln) for ln in capsys.readouterr().out.splitlines() if ln.startswith("{")]
    assert [r["variant"] for r in recs] == ["step", "accumulate", "table_only", "autograd_grad", "fwd", "raw"]
    assert all(r["points"] == 64 and r["wall_ms"] > 0 and r["device_span_ms"] is None for r in recs)
    dh.main(["--device", "cpu", "--sizes", "64", "--repeat", "1", "--points-kind", "coherent",
             "--configs", ";lpt=2", "--log2-table", "12"])
    recs = [json.loads(ln) for ln in capsys.readouterr().out.splitlines() if ln.startswith("{")]
    assert [(r["config"], r["points_kind"]) for r in recs] == [("default", "coherent"), ("lpt=2", "coherent")]
    assert all(r["log2_T"] == 12 and r["pipelined_ms"] > 0 for r in recs)
    assert tuning.HASHGRID["cpu"] == before
    with pytest.raises(SystemExit, match="nope"):
        dh.main(["--device", "cpu", "--sizes", "64", "--repeat", "1", "--configs", "nope=1"])
    assert tuning.HASHGRID["cpu"] == before


def test_bench_hashgrid_morton_points(capsys):
    """bench_hashgrid.py's ``sorted`` points are its ``random`` points in Morton order (codes checked on
    hand cases: x in bit 0, y in bit 1, z in bit 2 of each triple; the box corners give 0 and 2^30 - 1),
    and diag_hashgrid_overhead.py --sort-cost times that ordering."""
    import json

    import torch

    from benchmarks import bench_hashgrid as bh
    from benchmarks.diag import diag_hashgrid_overhead as dh

    cell = 1.2 / 1024
    x = torch.tensor([[-0.6, -0.6, -0.6], [0.6, 0.6, 0.6], [-0.6 + 1.5 * cell, -0.6, -0.6],
                      [-0.6, -0.6 + 1.5 * cell, -0.6], [-0.6, -0.6, -0.6 + 1.5 * cell],
                      [-0.6 + 2.5 * cell, -0.6, -0.6]])
    assert bh.morton_codes(x).tolist() == [0, (1 << 30) - 1, 1, 2, 4, 8]
    rnd = bh.make_points(2000, "random", torch.Generator().manual_seed(3))
    srt = bh.make_points(2000, "sorted", torch.Generator().manual_seed(3))
    codes = bh.morton_codes(srt)
    assert bool((codes[1:] >= codes[:-1]).all())
    assert torch.equal(torch.sort(rnd, dim=0).values, torch.sort(srt, dim=0).values)
    dh.main(["--device", "cpu", "--sizes", "64", "--repeat", "1", "--points-kind", "sorted", "--sort-cost",
             "--configs", ""])
    recs = [json.loads(ln) for ln in capsys.readouterr().out.splitlines() if ln.startswith("{")]
    assert [r["bench"] for r in recs] == ["diag_hashgrid_sort", "diag_hashgrid_config"]
    assert recs[0]["wall_ms"] > 0 and recs[1]["points_kind"] == "sorted"


def test_bench_mesh_report_reports_a_closed_torus(capsys):
    """benchmarks/bench_mesh_report.py times both mesh reports of its torus: closed, genus 1 (Euler 0)."""
    import json

    from benchmarks import bench_mesh_report as bm

    bm.main(["--device", "cpu", "--faces", "2000", "--repeat", "1"])
    recs = [json.loads(ln) for ln in capsys.readouterr().out.splitlines()]
    assert [r["op"] for r in recs] == ["general", "mesh_report"]
    assert all(r["watertight"] and r["euler_characteristic"] == 0 and r["faces"] == 2 * 32 * 32 for r in recs)


def test_bench_tetgrid_densify_prune_runs_on_cpu(capsys):
    """benchmarks/bench_tetgrid.py --part densify_prune: every stage prints a line, the last one the
    canonical form of the grid's tets (checked equal to the grid's own inside the benchmark)."""
    import json

    from benchmarks import bench_tetgrid as bt

    bt.main(["--part", "densify_prune", "--grid-points", "3000", "--device", "cpu"])
    recs = [json.loads(ln) for ln in capsys.readouterr().out.splitlines()]
    assert [r["stage"] for r in recs] == ["init+triangulate", "densify", "rebuild_after_densify", "prune",
                                          "rebuild_after_prune", "canonical_tets"]
    assert recs[-1]["tets"] == recs[-2]["tets"] > 0 and recs[-1]["ms"] > 0
