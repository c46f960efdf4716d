"""Where a finished training run's wall time went, from its own logs (no device needed).

Reads ``<run>/train.log`` (the ``adele_progress`` lines every ``log_every`` iterations, the tet-grid
lines: ``tetgrid rebuild #k (sync, backend, full|repair) ... in S s``, ``densify #k ... in S s``, ``prune #k
... in S s``, and the trainer's ``after iteration N: preview S s, checkpoint S s on the training thread``)
and, when present, ``metrics.json`` (setup / training / evaluation seconds). Every grid event is
placed in the logging window (between two progress lines) whose timestamps enclose it. Per window:
wall = the progress lines' training clock difference; ``other`` = wall - rebuilds - densify/prune -
previews/checkpoints (their training-thread seconds; logs of runs before that line have none); the
phases below split the run by the volumetric weight (``lambda_vol > 0``: hybrid) and, in the hybrid part,
at the first change of the grid's point count (densification).

Prints JSON lines (one per phase, then one total) and a markdown table::

    python benchmarks/run_timeline.py benchmarks/results/h100_s7_run_bench_dtu_full_train.log \\
        --metrics benchmarks/results/h100_s7_run_bench_dtu_full_metrics.json

``bump_s``: the windows that begin at a multiple of ``--every`` (500: the preview written after that
iteration), minus the phase's median ``other`` per iteration over their iterations, summed: in logs with the
preview / checkpoint lines, what those lines' own seconds leave unexplained (e.g. slower steps after a
preview); in older logs, the cost of the previews and checkpoints, roughly.
"""
from __future__ import annotations

import argparse
import json
import re
import statistics
from datetime import datetime

_TS = r"^(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3}) "
_PROGRESS = re.compile(_TS + r".*adele_progress: it (\d+) .*?points (\d+) .*?lambda_vol ([\d.]+) .*?time ([\d.]+)s")
_REBUILD = re.compile(_TS + r".*tetgrid rebuild #\d+ \((\w+), [\w-]+, (\w+)\).* in ([\d.]+) s")
_EVENT = re.compile(_TS + r".*tetgrid (densify|prune) #\d+: .* in ([\d.]+) s")
_SIDE = re.compile(_TS + r".*after iteration \d+: (.*) on the training thread")
_SIDE_PART = re.compile(r"(preview|checkpoint) ([\d.]+) s")
KINDS = ("full", "repair", "densify", "prune", "preview", "checkpoint")


def _t(s: str) -> float:
    return datetime.strptime(s, "%Y-%m-%d %H:%M:%S,%f").timestamp()


def parse(lines):
    """-> (progress [(ts, it, points, lambda_vol, train_s)], events [(ts, kind, seconds)]); kind is
    ``full`` / ``repair`` (rebuilds; a background swap counts as ``full``), ``densify`` / ``prune`` or
    ``preview`` / ``checkpoint`` (the training thread's share)."""
    prog, ev = [], []
    for ln in lines:
        m = _PROGRESS.match(ln)
        if m:
            prog.append((_t(m[1]), int(m[2]), int(m[3]), float(m[4]), float(m[5])))
            continue
        m = _REBUILD.match(ln)
        if m:
            ev.append((_t(m[1]), "repair" if m[3] == "repair" else "full", float(m[4])))
            continue
        m = _EVENT.match(ln)
        if m:
            ev.append((_t(m[1]), m[2], float(m[3])))
            continue
        m = _SIDE.match(ln)
        if m:
            ev.extend((_t(m[1]), kind, float(sec)) for kind, sec in _SIDE_PART.findall(m[2]))
    return prog, ev


def windows(prog, ev):
    """One dict per logging window (it_from, it_to]: wall, per-kind event seconds, other, phase."""
    out = []
    densified = False
    for (t0, i0, _, _, s0), (t1, i1, pts, lv, s1) in zip(prog, prog[1:]):
        if i1 <= i0:  # a resumed run logs its first iteration again
            continue
        densified = densified or pts != prog[0][2]
        w = {"it_from": i0, "it_to": i1, "wall": s1 - s0, **{k: 0.0 for k in KINDS},
             "phase": "mesh only" if lv == 0 else
             "hybrid, " + ("grid densified / pruned" if densified else f"{prog[0][2]} initial points")}
        for te, kind, sec in ev:
            if t0 < te <= t1:
                w[kind] += sec
        w["other"] = w["wall"] - sum(w[k] for k in KINDS)
        out.append(w)
    return out


def phases(ws, every: int):
    """Consecutive windows with the same phase label, summed; ``bump_s`` as in the module docstring."""
    groups = []
    for w in ws:
        if groups and groups[-1][0] == w["phase"]:
            groups[-1][1].append(w)
        else:
            groups.append((w["phase"], [w]))
    rows = []
    for name, g in groups:
        its = sum(w["it_to"] - w["it_from"] for w in g)
        per_it = [w["other"] / (w["it_to"] - w["it_from"]) for w in g]
        med = statistics.median(per_it)
        # the events of iteration m (a multiple of every) run after its progress line: window [m, m + log)
        bump = sum(w["other"] - med * (w["it_to"] - w["it_from"]) for w in g
                   if every > 0 and w["it_from"] > 0 and (w["it_to"] - 1) // every > (w["it_from"] - 1) // every)
        r = {"phase": name, "it_from": g[0]["it_from"], "it_to": g[-1]["it_to"], "iterations": its,
             "wall_s": sum(w["wall"] for w in g)}
        for k in KINDS + ("other",):
            r[k + "_s"] = sum(w[k] for w in g)
        r.update({"other_ms_per_it_median": 1e3 * med, "bump_s": bump})
        rows.append({k: (round(v, 3) if isinstance(v, float) else v) for k, v in r.items()})
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("train_log")
    ap.add_argument("--metrics", help="the run's metrics.json (setup / training / evaluation seconds)")
    ap.add_argument("--every", type=int, default=500, help="preview / checkpoint period (iterations)")
    args = ap.parse_args(argv)
    with open(args.train_log) as f:
        prog, ev = parse(f)
    if len(prog) < 2:
        raise SystemExit(f"{args.train_log}: fewer than two adele_progress lines")
    rows = phases(windows(prog, ev), args.every)
    for r in rows:
        print(json.dumps({"bench": "run_timeline", **r}))
    total = {"bench": "run_timeline", "phase": "all logged windows", "it_from": rows[0]["it_from"],
             "it_to": rows[-1]["it_to"]}
    for k in ("iterations", "wall_s") + tuple(k + "_s" for k in KINDS) + ("other_s", "bump_s"):
        total[k] = round(sum(r[k] for r in rows), 3)
    total["before_first_window_s"] = round(prog[0][4], 3)
    if args.metrics:
        with open(args.metrics) as f:
            m = json.load(f)
        for k in ("setup_time_s", "train_time_s", "eval_time_s", "wall_time_s"):
            if k in m:
                total[k] = m[k]
    print(json.dumps(total))
    print("\n| phase | iterations | wall s | full builds s | repairs s | densify + prune s | previews + checkpoints s "
          "| rest s | rest ms / it (median window) | 500-it bumps s |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in rows + [total]:
        med = r.get("other_ms_per_it_median")
        print(f"| {r['phase']} (its {r['it_from']}-{r['it_to']}) | {r['iterations']} | {r['wall_s']:.1f} | "
              f"{r['full_s']:.1f} | {r['repair_s']:.1f} | {r['densify_s'] + r['prune_s']:.1f} | "
              f"{r['preview_s'] + r['checkpoint_s']:.1f} | {r['other_s']:.1f} | "
              f"{'' if med is None else f'{med:.0f}'} | {r['bump_s']:.1f} |")


if __name__ == "__main__":
    main()
