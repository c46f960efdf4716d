"""What the parts of the Warp Delaunay share: their Warp modules and module options, the error they
raise, and the device-array helpers of the host code (scan, compaction, concatenation).

Warp modules. The kernels are spread over five Warp modules so that a cold compile runs in parallel
(:mod:`adele.train.kernel_preload` compiles :data:`WARP_MODULES` side by side): as one module they took
~20 s for sm_90 and 8-12 s on a 2-core CPU, split 3.5 s (host) / 4.1 s (star) / 2.2 s (apex) /
2.3 s (check) / 1.0 s (waves) there. A Warp module is a compile unit, not a file: every kernel names its
module in its decorator, whichever file holds it (a bare ``@wp.kernel`` would open a module of its own
that the preload does not know, ``tests/train/test_kernel_preload.py`` checks), and each ``wp.func`` is
compiled into every module whose kernels call it. The host module, named after :mod:`.warp` (importing
that file defines every kernel), holds the grid construction, compaction and bookkeeping kernels.
Every module gets the same options (:data:`_OPTIONS`): set them here only.
"""

from __future__ import annotations

from adele.ops._wp import wp

_OPTIONS = {"enable_backward": False, "max_unroll": 1}

_M_HOST = "adele.delaunay.warp"  # grid construction, compaction, face keys, repair bookkeeping
_M_STAR = "adele_delaunay_star"  # the gift-wrapping star kernel
_M_APEX = "adele_delaunay_apex"  # apex searches: single faces, waves, hull proofs, conflict regions
_M_CHECK = "adele_delaunay_check"  # exact predicate checks of a triangulation and the face matchings
_M_WAVES = "adele_delaunay_waves"  # the wave bookkeeping (keys, de-duplication, open faces)
#: every Warp module holding Delaunay kernels (compile them all before the first build), host module first
WARP_MODULES = (_M_HOST, _M_STAR, _M_APEX, _M_CHECK, _M_WAVES)
for _m in WARP_MODULES:
    wp.set_module_options(_OPTIONS, module=_m)


@wp.kernel(module=_M_HOST)
def _k_scatter(flags: wp.array(dtype=wp.int32), offs: wp.array(dtype=wp.int32), out: wp.array(dtype=wp.int32)):
    i = wp.tid()
    if flags[i] == 1:
        out[offs[i]] = i


# ------------------------------------------------------------------------------------------------
# host helpers


def _sync(device):
    wp.synchronize_device(device)


def _exclusive_scan(counts, device):
    offs = wp.empty(len(counts), dtype=wp.int32, device=device)
    wp.utils.array_scan(counts, offs, inclusive=False)
    return offs


def _total(counts, offs) -> int:
    n = len(counts)
    if n == 0:
        return 0
    return int(offs[n - 1:n].numpy()[0]) + int(counts[n - 1:n].numpy()[0])


def _compact_indices(flags, device):
    """Indices i with flags[i] == 1 (int32, ascending)."""
    n = len(flags)
    if n == 0:
        return wp.empty(0, dtype=wp.int32, device=device)
    offs = _exclusive_scan(flags, device)
    m = _total(flags, offs)
    out = wp.empty(max(m, 1), dtype=wp.int32, device=device)
    if m:
        wp.launch(_k_scatter, dim=n, inputs=[flags, offs, out], device=device)
    return out[:m]


class WarpDelaunayError(RuntimeError):
    """The Warp triangulation could not be completed (star failures or failed certification)."""


def _concat(chunks, dtype, device):
    chunks = [c for c in chunks if c is not None and len(c)]
    if not chunks:
        return wp.empty(0, dtype=dtype, device=device)
    if len(chunks) == 1:
        return chunks[0]
    out = wp.empty(sum(len(c) for c in chunks), dtype=dtype, device=device)
    o = 0
    for c in chunks:
        wp.copy(out, c, dest_offset=o, src_offset=0, count=len(c))
        o += len(c)
    return out
