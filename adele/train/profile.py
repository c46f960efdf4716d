"""``adele-profile``: run N training steps with stage timers on and print where the time goes.

Usage::

    adele-profile --config configs/demo.yaml --device cpu --steps 20 --warmup 3 [--at 1500]
                  [--trace trace.json] [--json out.json] [section.key=value ...]

The stages are the trainer's own named timers (:mod:`adele.train.timers`; nested stages are shown
indented, a parent's time includes its children): SDF at grid vertices, marching tets, clip, rasterize,
interpolate, offset sampling, colour MLP, blend, antialias, losses, volumetric (occupancy update +
NeuS), backward, optimiser, rebuild, densify/prune. With timers on, every stage boundary synchronises
the device, so the sum is the true step time; normal training runs with them off.

``--at IT`` starts the profiled window at iteration IT of the schedule (e.g. after the volumetric
branch has faded out) by fast-forwarding the iteration counter without training; useful to profile the
mesh-only phase. Fast-forwarding alone profiles the untrained initial sphere, which covers far more
pixels than a trained surface (at the paper's scale 81% of each view instead of the object's ~21%), so
its shading stages are pessimistic; ``--train K`` first trains K real steps from iteration 0 (e.g. 300:
object-shaped mesh, grown offset-sampling sigma), then applies ``--at``. ``--checkpoint RUN/checkpoints``
starts from a trained state instead (its iteration, unless ``--at`` is given). Peak memory: torch CUDA allocator high-water mark and Warp's mempool high-water mark on
CUDA; the process peak RSS on CPU. ``--trace`` writes a torch.profiler chrome trace of the profiled steps.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import torch

# stage display order and nesting (child -> parent)
STAGES = [
    ("sdf_grid", None), ("marching_tets", None), ("data", None), ("clip", None), ("rasterize", None),
    ("interpolate", None), ("offset_sampling", None), ("color_mlp", None), ("blend", None),
    ("antialias", None), ("losses", None), ("occupancy", None), ("volumetric", None), ("backward", None),
    ("optimizer", None), ("densify_prune", None), ("rebuild", None),
]


def format_table(summary: dict, step_ms: float) -> str:
    rows = [f"{'stage':<18}{'ms/step':>10}{'share':>8}{'calls':>8}"]
    known = [s for s, _ in STAGES if s in summary]
    extra = sorted(k for k in summary if k not in dict(STAGES))
    for k in known + extra:
        ms, n = summary[k]
        rows.append(f"{k:<18}{ms:>10.2f}{100 * ms / max(step_ms, 1e-9):>7.1f}%{n:>8d}")
    acc = sum(summary[k][0] for k in known + extra)
    rows.append(f"{'(sum of stages)':<18}{acc:>10.2f}{100 * acc / max(step_ms, 1e-9):>7.1f}%")
    rows.append(f"{'step (wall)':<18}{step_ms:>10.2f}{100.0:>7.1f}%")
    return "\n".join(rows)


def profile(cfg, scene, device="cpu", steps: int = 20, warmup: int = 3, at: int | None = None,
            trace: str | None = None, checkpoint: str | dict | None = None, top: int = 0, free_steps: int = 0,
            train_steps: int = 0) -> dict:
    """Run ``warmup`` untimed then ``steps`` timed trainer steps; returns a JSON-able report.
    ``checkpoint``: start from this checkpoint (file or run/checkpoints directory, or its loaded
    state) instead of the initial state, e.g. to profile a trained grid. ``top > 0``: run torch.profiler over the timed
    steps and add its ``top`` most expensive ops (device time on CUDA, CPU time otherwise) as
    ``report["ops"]`` (a text table). ``free_steps > 0``: afterwards run that many more steps with the
    stage timers off (no per-stage synchronisation, as in training) and report their mean wall time as
    ``step_ms_free``."""
    from adele.device import device_name, peak_memory, resolve_device
    from adele.train.timers import StageTimers
    from adele.train.trainer import Trainer

    dev = resolve_device(device)
    timers = StageTimers(enabled=False, device=dev.torch)
    tr = Trainer(cfg, scene, dev, run_dir=None, timers=timers, build_grid=checkpoint is None)
    if checkpoint:
        from adele.train.checkpoint import load_checkpoint

        st = checkpoint if isinstance(checkpoint, dict) else load_checkpoint(checkpoint, map_location=dev.torch)
        tr.load_state_dict(st)
    for _ in range(int(train_steps)):  # real training before the fast-forward (module doc)
        tr.step()
    if at:
        tr.iteration = int(at)
    for _ in range(warmup):
        tr.step()
    start_it = tr.iteration
    if dev.is_cuda:
        torch.cuda.reset_peak_memory_stats(dev.torch)
        torch.cuda.synchronize(dev.torch)
    timers.enabled = True
    timers.reset()
    prof = None
    if trace or top > 0:
        from torch.profiler import ProfilerActivity, profile as tprof

        acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if dev.is_cuda else [])
        prof = tprof(activities=acts)
        prof.__enter__()
    t0 = time.perf_counter()
    faces = []
    for _ in range(steps):
        st = tr.step()
        faces.append(st["faces"])
    if dev.is_cuda:
        torch.cuda.synchronize(dev.torch)
    wall = time.perf_counter() - t0
    if prof is not None:
        prof.__exit__(None, None, None)
        if trace:
            prof.export_chrome_trace(trace)
    summ = timers.summary(steps)
    step_ms = 1000.0 * wall / max(steps, 1)
    ops = None
    if prof is not None and top > 0:
        key = "self_device_time_total" if dev.is_cuda else "self_cpu_time_total"
        try:
            ops = prof.key_averages().table(sort_by=key, row_limit=int(top))
        except Exception:  # noqa: BLE001 - older torch spells it cuda
            ops = prof.key_averages().table(sort_by=key.replace("device", "cuda"), row_limit=int(top))
    timers.enabled = False
    step_ms_free = None
    if free_steps > 0:
        if dev.is_cuda:
            torch.cuda.synchronize(dev.torch)
        t1 = time.perf_counter()
        for _ in range(free_steps):
            tr.step()
        if dev.is_cuda:
            torch.cuda.synchronize(dev.torch)
        step_ms_free = 1000.0 * (time.perf_counter() - t1) / free_steps
    return {
        "device": device_name(dev), "device_spec": dev.name, "steps": steps, "start_iteration": start_it,
        "step_ms": step_ms, "stages_ms": {k: v[0] for k, v in summ.items()},
        "stage_calls": {k: v[1] for k, v in summ.items()}, "points": tr.grid.num_points,
        "faces_mean": float(sum(faces) / max(len(faces), 1)), "memory": peak_memory(dev.torch),
        "table": format_table(summ, step_ms), "trace": trace, "ops": ops,
        "free_steps": int(free_steps), "step_ms_free": step_ms_free,
    }


def main(argv=None) -> int:
    from adele.config import ConfigError, load_config

    p = argparse.ArgumentParser(prog="adele-profile", description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default=None, help="YAML config (default: paper defaults)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--at", type=int, default=None, help="schedule iteration to profile at (fast-forward)")
    p.add_argument("--train", type=int, default=0, help="train this many real steps first (before --at)")
    p.add_argument("--trace", default=None, help="write a chrome trace (torch.profiler) here")
    p.add_argument("--checkpoint", default=None, help="start from this checkpoint (file or directory)")
    p.add_argument("--top", type=int, default=0,
                   help="also print the N most expensive ops of the timed steps (torch.profiler)")
    p.add_argument("--free-steps", type=int, default=0,
                   help="then time this many steps with the stage timers off (training's real step time)")
    p.add_argument("--json", default=None, help="also write the report as JSON here")
    p.add_argument("--work-dir", default=None, help="where the synthetic scene is generated (default: cache)")
    p.add_argument("overrides", nargs="*", help="section.key=value overrides")
    p.add_argument("--trust-legacy-checkpoint", action="store_true",
                   help="accept a --checkpoint of an older adele (pickled numpy arrays; only if you wrote it "
                   "yourself) and rewrite it in the safe format")
    a = p.parse_args(argv)
    from adele.cliargs import output_file
    from adele.device import DeviceError, resolve_device

    def fail(msg: str) -> int:
        print(f"adele-profile: error: {msg}", file=sys.stderr)
        return 2

    # everything that can be checked before work starts: numbers, config, device, files, checkpoint, scene
    if a.steps < 1 or a.warmup < 0 or a.top < 0 or a.free_steps < 0 or a.train < 0 or (a.at is not None and a.at < 0):
        return fail("--steps must be >= 1 and --warmup, --top, --free-steps, --train, --at >= 0")
    try:
        cfg = load_config(a.config, a.overrides)
    except ConfigError as e:
        return fail(str(e))
    try:
        resolve_device(a.device)
    except DeviceError as e:
        return fail(f"--device: {e}")
    for path, opt in ((a.trace, "--trace"), (a.json, "--json")):
        msg = output_file(path, opt) if path else None
        if msg:
            return fail(msg)
    if a.work_dir and os.path.exists(a.work_dir) and not os.path.isdir(a.work_dir):
        return fail(f"--work-dir: {a.work_dir} is not a directory")
    state = None
    if a.checkpoint:
        from adele.train.checkpoint import CheckpointError, open_checkpoint

        try:
            found = open_checkpoint(a.checkpoint, trust_legacy=a.trust_legacy_checkpoint)
        except (FileNotFoundError, CheckpointError) as e:
            return fail(f"--checkpoint: {e}")
        for _, why in found.skipped:
            print(f"adele-profile: warning: {why}; using an earlier checkpoint", file=sys.stderr)
        state = found.state
    from adele.data import DatasetError, load_scene

    try:
        scene = load_scene(cfg.data, a.work_dir)
    except DatasetError as e:
        return fail(str(e))
    if state is not None and found.legacy:  # trusted: rewrite it so that it needs no trust next time
        from adele.train.checkpoint import FORMAT, migrate_legacy

        migrate_legacy(found)
        print(f"adele-profile: rewrote {found.path} in the safe checkpoint format ({FORMAT})", file=sys.stderr)
    rep = profile(cfg, scene, a.device, a.steps, a.warmup, a.at, a.trace, state, a.top, a.free_steps,
                  train_steps=a.train)
    print(f"adele-profile: {rep['steps']} steps from iteration {rep['start_iteration']} on {rep['device']} "
          f"({rep['points']} grid points, {rep['faces_mean']:.0f} triangles on average)")
    print(rep["table"])
    print("peak memory: " + ", ".join(f"{k} {v:.1f}" for k, v in rep["memory"].items()))
    if rep["step_ms_free"] is not None:
        print(f"step without stage timers: {rep['step_ms_free']:.2f} ms ({rep['free_steps']} steps)")
    if rep["ops"]:
        print(rep["ops"])
    if a.trace:
        print(f"chrome trace: {a.trace}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({k: v for k, v in rep.items() if k not in ("table", "ops")}, f, indent=2)
    print(json.dumps({k: rep[k] for k in ("device", "steps", "step_ms", "step_ms_free", "stages_ms", "points",
                                          "faces_mean")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
