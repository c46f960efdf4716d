"""Per-device tuning of the ops, and the choice between an op's Warp and torch implementations.

The tables are dicts keyed by device type (``"cpu"``, ``"cuda"``), then by parameter. The ops read them
at every call, so tests and benchmarks may change them between calls (``benchmarks/bench_raster.py
--set rasterize.queue_threads.cuda=32`` goes through :func:`override`). None of them changes a result
beyond float summation order (the rasterizer's and the hash grid's atomics on CUDA); they trade speed,
and the hash grid's ``regather`` memory for time. The hash grid's table starts from the
``ADELE_HASHGRID_*`` environment switches (:mod:`adele.envvars`, read once at import).

Switches between implementations (``ADELE_SH_BACKEND``, ``ADELE_SOFTPLUS_GRAD``) are read at every call
by :func:`choose_backend`.
"""

from __future__ import annotations

import ast

from .. import envvars

__all__ = ["RASTERIZE", "INTERPOLATE", "HASHGRID", "HASHGRID_CPU_SPLIT_MIN", "TABLES", "override", "choose_backend"]

#: :func:`adele.ops.rasterize.rasterize`:
#:
#: - ``big_triangle_pixels``: estimated cost (lines walked + covered pixels) above which a triangle goes to
#:   the queue kernel, shared by ``queue_threads`` threads, instead of being drawn by its own thread (None:
#:   no limit);
#: - ``queue_groups``: thread groups of the queue kernel (grid-stride over the queue);
#: - ``queue_threads``: threads sharing one queued triangle;
#: - ``prep_clears``: the vertex-projection launch also clears the z-buffer (one launch less on CUDA; on the
#:   CPU torch's fill is faster than a serial Warp loop);
#: - ``early_z``: depth test before the atomic (saves atomics on CUDA; a mispredicted branch on the CPU);
#: - ``span_min``: lines of fewer pixels + 1 are tested pixel by pixel, without span bounds;
#: - ``bwd_run``: pixels of a row per backward thread (the gradients of one triangle summed before the atomics).
RASTERIZE = {
    "cpu": {"big_triangle_pixels": None, "queue_groups": 1, "queue_threads": 1, "prep_clears": False,
            "early_z": 0, "span_min": 4, "bwd_run": 4},
    "cuda": {"big_triangle_pixels": 512, "queue_groups": 1024, "queue_threads": 128, "prep_clears": True,
             "early_z": 1, "span_min": 4, "bwd_run": 4},
}

#: :func:`adele.ops.interpolate.interpolate`: ``bwd_run`` pixels of a row per backward thread (<= 32; the
#: attribute gradients of one triangle summed before the atomics).
INTERPOLATE = {"cpu": {"bwd_run": 4}, "cuda": {"bwd_run": 4}}


def _hashgrid_defaults(dev: str, lpt: int, pair: int, regather: int, agg: int = 0, rowpair: int = 0) -> dict:
    """One device type's hash-grid variant: the given defaults, overridden by ``ADELE_HASHGRID_<KEY>`` and then
    by ``ADELE_HASHGRID_<DEV>_<KEY>``."""
    base = {"LPT": lpt, "VEC": 1, "PAIR": pair, "MAXREG": 0, "BLOCK": 256, "REGATHER": regather, "AGG": agg,
            "ROWPAIR": rowpair}
    out = {}
    for key, default in base.items():
        v = envvars.get(f"ADELE_HASHGRID_{dev.upper()}_{key}")
        if v is None:
            v = envvars.get(f"ADELE_HASHGRID_{key}")
        out[key.lower()] = default if v is None else v
    c = {k: out[k] for k in ("lpt", "vec", "pair", "maxreg")}
    c["vec"] = c["vec"] != 0
    c["block_dim"] = out["block"]
    for k in ("regather", "agg", "rowpair"):
        c[k] = out[k] != 0
    return c


#: :func:`adele.ops.hashgrid_warp.hashgrid_encode_warp`, the kernel variant of new launches per device type:
#: ``lpt`` levels per thread (1..16), ``vec`` vector row accesses / reductions, ``pair`` F = 2 x-pair
#: merging (bit 1: gradient reductions, bit 2: forward gathers), ``maxreg`` register cap of the forward /
#: backward kernels (0: the compiler's choice), ``block_dim`` threads per block (CUDA), ``regather`` (the
#: forward stores no ``dy_dx`` and the backward recomputes it from the table rows: 24 bytes less activation
#: memory per point and level for F = 2, one more gather pass, bit-identical gradients), ``agg``
#: (warp-aggregated table-gradient scatter; CUDA only, needs ``vec``), ``rowpair`` (the forward stores two
#: levels' features per 16-byte store; F = 2, ``vec``, ``lpt >= 2``). A CPU launch is serial (split by level
#: over threads, ``ADELE_CPU_LAUNCH_THREADS``): one level per thread keeps one level's table in cache, and
#: pairing only adds an unpredictable branch there. :mod:`adele.ops.hashgrid_warp` explains each.
HASHGRID = {"cuda": _hashgrid_defaults("cuda", 4, 1, 0, agg=1, rowpair=1), "cpu": _hashgrid_defaults("cpu", 1, 0, 0)}

#: fewest point-levels per part of a hash-grid CPU launch split over threads (smaller problems: one launch)
HASHGRID_CPU_SPLIT_MIN = 1 << 15

#: the tables by op name (what :func:`override` and ``--set`` address)
TABLES = {"rasterize": RASTERIZE, "interpolate": INTERPOLATE, "hashgrid": HASHGRID}


def override(spec: str) -> tuple[str, object]:
    """Apply ``OP.KEY[.DEVICE]=VALUE`` to :data:`TABLES` (``DEVICE`` omitted: every device type), e.g.
    ``rasterize.big_triangle_pixels.cuda=128`` or ``interpolate.bwd_run=8``; ``VALUE`` is a Python literal
    (``None``, ``True``, ``32``). Returns ``(lhs, value)``; an unknown op, key or device raises ``ValueError``."""
    lhs, eq, rhs = spec.partition("=")
    parts = lhs.strip().split(".")
    if not eq or not rhs.strip() or len(parts) not in (2, 3):
        raise ValueError(f"{spec!r}: expected OP.KEY=VALUE or OP.KEY.DEVICE=VALUE")
    table = TABLES.get(parts[0])
    if table is None:
        raise ValueError(f"{spec!r}: no tuning table {parts[0]!r} (one of {', '.join(TABLES)})")
    devices = [parts[2]] if len(parts) == 3 else list(table)
    for d in devices:
        if d not in table:
            raise ValueError(f"{spec!r}: no device type {d!r} (one of {', '.join(table)})")
        if parts[1] not in table[d]:
            raise ValueError(f"{spec!r}: {parts[0]} has no {parts[1]!r} (one of {', '.join(table[d])})")
    try:
        value = ast.literal_eval(rhs.strip())
    except (ValueError, SyntaxError):
        raise ValueError(f"{spec!r}: the value must be a Python literal (None, True, 32, ...)") from None
    for d in devices:
        table[d][parts[1]] = value
    return lhs.strip(), value


def choose_backend(backend: str, switch: str, warp_ok: bool, what: str) -> str:
    """``"warp"`` or ``"torch"`` for an op with both implementations: ``backend`` is ``"warp"``, ``"torch"`` or
    ``"auto"``; ``"auto"`` first takes the environment switch ``switch`` (:mod:`adele.envvars`, for A/B
    timings), and if that is unset or ``"auto"`` too, Warp exactly when ``warp_ok`` (the inputs suit the Warp
    kernel). Another ``backend`` raises ``ValueError`` naming ``what``; a misspelt switch raises naming it."""
    if backend not in ("auto", "warp", "torch"):
        raise ValueError(f"{what}: backend must be 'auto', 'warp' or 'torch', got {backend!r}")
    if backend == "auto":
        backend = envvars.get(switch)
    if backend == "auto":
        return "warp" if warp_ok else "torch"
    return backend
