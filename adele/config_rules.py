"""The value rules of every configuration field, in one table: :data:`RULES`, keyed by ``"section.key"``.

:mod:`adele.config` checks each value against its rule as it is read (YAML file or ``section.key=value``
override, after type conversion) and the relations between fields (:data:`CROSS_RULES`) once the whole
configuration is assembled, so a bad value fails at load, naming the key, before anything is written.
A rule accepts ``None`` only when it is declared ``optional`` (the field's type is ``Optional[...]``);
``tests/config/test_config_rules.py`` checks that every dataclass field of :mod:`adele.config` has a rule of
its type, so a new field cannot go unchecked.

This module imports nothing from :mod:`adele.config`: the checks return an error message (``None`` when
the value is fine) and the loader raises :class:`adele.config.ConfigError` with it.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Callable, Optional


@dataclass(frozen=True)
class Rule:
    """``kind``: int | float | bool | str | vector (the field's type); ``check``: value -> message or None."""

    kind: str
    check: Callable[[object], Optional[str]]
    optional: bool = False
    describe: str = ""

    def __call__(self, value) -> Optional[str]:
        if value is None:
            return None if self.optional else "must be set (None is not allowed)"
        return self.check(value)


def _bounds(lo, hi, lo_open, hi_open) -> str:
    if lo is not None and hi is not None:
        return f"in {'(' if lo_open else '['}{lo}, {hi}{')' if hi_open else ']'}"
    if lo is not None:
        return f"{'>' if lo_open else '>='} {lo}"
    if hi is not None:
        return f"{'<' if hi_open else '<='} {hi}"
    return "a finite number"


def _in_range(v, lo, hi, lo_open, hi_open) -> bool:
    if not math.isfinite(v):
        return False
    if lo is not None and (v <= lo if lo_open else v < lo):
        return False
    return not (hi is not None and (v >= hi if hi_open else v > hi))


def integer(lo: Optional[int] = None, hi: Optional[int] = None, optional: bool = False) -> Rule:
    """An int in [lo, hi] (None: unbounded on that side)."""
    what = _bounds(lo, hi, False, False)

    def check(v):
        if isinstance(v, bool) or not isinstance(v, int):
            return f"expected an integer, got {v!r}"
        return None if _in_range(v, lo, hi, False, False) else f"must be {what}, got {v}"

    return Rule("int", check, optional, f"integer {what}")


def number(lo: Optional[float] = None, hi: Optional[float] = None, lo_open: bool = False, hi_open: bool = False,
           optional: bool = False) -> Rule:
    """A finite float in the interval (``*_open``: the bound itself excluded)."""
    what = _bounds(lo, hi, lo_open, hi_open)

    def check(v):
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            return f"expected a number, got {v!r}"
        return None if _in_range(float(v), lo, hi, lo_open, hi_open) else f"must be {what}, got {v}"

    return Rule("float", check, optional, f"number {what}")


def positive(optional: bool = False) -> Rule:
    return number(0.0, lo_open=True, optional=optional)


def flag(optional: bool = False) -> Rule:
    def check(v):
        return None if isinstance(v, bool) else f"expected true or false, got {v!r}"

    return Rule("bool", check, optional, "true | false")


def one_of(*values: str, casefold: bool = False) -> Rule:
    """A string from ``values`` (``casefold``: compared in lower case, as the loaders do)."""

    def check(v):
        s = str(v).lower() if casefold else v
        return None if s in values else f"expected one of {', '.join(values)}, got {v!r}"

    return Rule("str", check, False, " | ".join(values))


def text(optional: bool = False, pattern: Optional[str] = None, what: str = "a non-empty string") -> Rule:
    """A non-empty string (matching ``pattern`` in full when given)."""

    def check(v):
        if not isinstance(v, str) or not v.strip():
            return f"expected {what}, got {v!r}"
        if pattern is not None and not re.fullmatch(pattern, v):
            return f"expected {what}, got {v!r}"
        return None

    return Rule("str", check, optional, what)


def vector(n: int, element: Rule, nonzero: bool = False) -> Rule:
    """A tuple of ``n`` numbers, each satisfying ``element`` (``nonzero``: not all zero)."""

    def check(v):
        if not isinstance(v, (tuple, list)) or len(v) != n:
            return f"expected a list of {n} numbers, got {v!r}"
        for i, x in enumerate(v):
            msg = element(x)
            if msg:
                return f"element {i}: {msg}"
        if nonzero and not any(float(x) != 0.0 for x in v):
            return f"must not be all zero, got {list(v)}"
        return None

    return Rule("vector", check, False, f"{n} numbers, each {element.describe}")


SEED = integer(0, 2**32 - 1)
FRACTION = number(0.0, 1.0, lo_open=True)  # (0, 1]
HASH_LOG2 = integer(1, 30)  # adele.model.hashgrid
SH_DEGREE = integer(1, 5)  # adele.ops.reference.sh_encode.MAX_DEGREE

#: every field of :class:`adele.config.Config`, keyed by "section.key" ("name" for the top level)
RULES: dict[str, Rule] = {
    "name": text(pattern=r"[A-Za-z0-9][A-Za-z0-9._+-]*",
                 what="a run name of letters, digits and . _ + - (it names runs/<name>_<time>)"),
    # data
    "data.format": one_of("synthetic", "blender", "neus", "colmap", "nerf_synthetic", "dtu", "idr", "bmvs",
                          "blendedmvs", casefold=True),
    "data.path": text(optional=True),
    "data.downscale": number(1.0),
    "data.background": one_of("white", "black", "random", casefold=True),
    "data.use_masks": flag(),
    "data.max_train_views": integer(1, optional=True),
    "data.max_test_views": integer(0, optional=True),
    "data.test_every": integer(0),
    "data.normalize": flag(),
    "data.synthetic_views": integer(1),
    "data.synthetic_test_views": integer(0),
    "data.synthetic_width": integer(8),
    "data.synthetic_height": integer(8),
    "data.synthetic_seed": SEED,
    "data.synthetic_gt_points": integer(1),
    "data.undistort": flag(),
    "data.allow_outside_paths": flag(),
    # model
    "model.backend": one_of("torch", "warp"),
    "model.hashgrid_regather": flag(optional=True),
    "model.bound": positive(),
    "model.n_levels": integer(1, 64),
    "model.n_features_per_level": integer(1, 64),
    "model.log2_hashmap_size": HASH_LOG2,
    "model.base_resolution": integer(1),
    "model.max_resolution": integer(1),
    "model.sdf_hidden": integer(1),
    "model.sdf_layers": integer(1),
    "model.geo_feat_dim": integer(1),
    "model.include_xyz": flag(),
    "model.sphere_radius": positive(),
    "model.color_hidden": integer(1),
    "model.color_layers": integer(0),
    "model.shade_precision": one_of("float32", "bfloat16"),
    "model.sh_degree": SH_DEGREE,
    "model.view_sh_degree": SH_DEGREE,
    "model.normals": one_of("analytic", "fd"),
    "model.fd_eps": positive(),
    "model.inv_variance_init": number(),
    "model.offset_sigma_init": positive(),
    "model.residual_sdf": flag(),
    "model.lambda_res": number(0.0),
    "model.base_mesh": text(optional=True),
    "model.base_mesh_space": one_of("original", "normalized"),
    "model.base_depth": text(optional=True),
    "model.base_grid_resolution": integer(2),
    "model.base_sign": one_of("winding", "parity"),
    "model.tsdf_voxel": positive(),
    "model.tsdf_trunc": positive(optional=True),
    "model.tsdf_keep_fraction": FRACTION,
    "model.background_model": one_of("constant", "env"),
    "model.env_levels": integer(1, 64),
    "model.env_features": integer(1, 64),
    "model.env_log2_hashmap_size": HASH_LOG2,
    "model.env_base_resolution": integer(1),
    "model.env_max_resolution": integer(1),
    "model.env_hidden": integer(1),
    "model.env_up": vector(3, number(), nonzero=True),
    "model.appearance": one_of("default", "unisdf"),
    "model.app_hidden": integer(1),
    "model.app_layers": integer(0),
    "model.blend_hidden": integer(1),
    "model.blend_layers": integer(0),
    "model.embedding_dim": integer(0),
    "model.embedding_novel": one_of("mean", "zero"),
    # grid
    "grid.n_init": integer(1),
    "grid.roi": one_of("sphere", "cube"),
    "grid.radius": positive(),
    "grid.cage_points": integer(32),  # adele.model.tetgrid
    "grid.backend": one_of("scipy", "tetgen", "warp", "auto"),
    "grid.rebuild_every": integer(1),
    "grid.background_rebuild": flag(),
    "grid.repair": flag(),
    "grid.densify": flag(),
    "grid.densify_start": integer(0),
    "grid.densify_every": integer(1),
    "grid.densify_until": integer(0),
    "grid.densify_fraction": FRACTION,
    "grid.max_points": integer(1),
    "grid.grad_ema_decay": number(0.0, 1.0, hi_open=True),
    "grid.prune": flag(),
    "grid.prune_start": integer(0),
    "grid.prune_every": integer(1),
    "grid.prune_with_densify": flag(),
    "grid.lr": number(0.0),
    "grid.seed": SEED,
    "grid.prune_until": integer(0, optional=True),
    "grid.roi_from_cameras": flag(),
    "grid.roi_scale": positive(),
    # render
    "render.mesh": flag(),
    "render.offset_sampling": flag(),
    "render.offset_samples_min": integer(1),
    "render.offset_samples_max": integer(1),
    "render.antialias": flag(),
    "render.shade_checkpoint": flag(),
    "render.shade_budget": integer(0),
    "render.near": positive(),
    "render.far": positive(),
    "render.volumetric": flag(),
    "render.occ_resolution": integer(1),
    "render.occ_update_every": integer(1),
    "render.occ_threshold": number(0.0),
    "render.max_samples_per_ray": integer(1),
    "render.step_size": positive(optional=True),
    "render.rays_init": integer(1),
    "render.rays_max": integer(1),
    "render.rays_min": integer(1),
    "render.target_samples": integer(1),
    "render.cos_anneal_end": integer(0),
    # train
    "train.iterations": integer(1),
    "train.joint_iterations": integer(0),
    "train.anneal_start": integer(0),
    "train.anneal_end": integer(0),
    "train.lambda_mesh_start": number(0.0),
    "train.lambda_mesh_end": number(0.0),
    "train.lambda_vol_start": number(0.0),
    "train.lambda_vol_end": number(0.0),
    "train.batch_images": integer(1),
    "train.grad_accum": integer(1),
    "train.pass_pixels": integer(0),
    "train.lr": positive(),
    "train.lr_inv_variance": positive(optional=True),
    "train.lr_offset_sigma": positive(optional=True),
    "train.betas": vector(2, number(0.0, 1.0, hi_open=True)),
    "train.weight_decay": number(0.0),
    "train.lambda_photo": number(0.0),
    "train.lambda_mask": number(0.0),
    "train.lambda_eik": number(0.0),
    "train.lambda_fairness": number(0.0),
    "train.seed": SEED,
    "train.deterministic": flag(),
    "train.tf32": flag(),
    "train.checkpoint_every": integer(0),
    "train.preview_every": integer(0),
    "train.preview_max_side": integer(0),
    "train.log_every": integer(0),
    "train.eval_every": integer(0),
    "train.lr_warmup": integer(0),
    "train.lr_warmup_start": FRACTION,
    "train.lr_final_factor": positive(),
    "train.keep_checkpoints": integer(0),
    "train.vertex_grad_clip": number(0.0),
    "train.lr_background": positive(optional=True),
    "train.lr_embedding": positive(optional=True),
    "train.viewer": flag(),
    "train.viewer_every": integer(1),
    "train.viewer_port": integer(0, 65535),
    "train.viewer_host": text(),
    "train.logger": one_of("none", "tensorboard", "wandb"),
    # eval
    "eval.chamfer_samples": integer(1),
    "eval.fscore_threshold": positive(),
    "eval.visibility_filter": flag(),
    "eval.cull_unseen": flag(),
    "eval.albedo_directions": integer(1),
    "eval.render_scale": positive(),
    "eval.supersample": integer(1),
    "eval.chamfer_crop": one_of("none", "roi"),
    "eval.crop_margin": number(0.0),
    "eval.gt_mesh": text(optional=True),
    "eval.gt_mesh_fscore": positive(),
    "eval.dense_extraction": integer(0, 1290),  # n^3 lattice points must stay below 2^31
}


def check_field(key: str, value) -> Optional[str]:
    """The error message for ``value`` of ``key`` ("section.key"), or None when it is valid (or the key
    has no rule: the completeness test, not the loader, catches a missing one)."""
    rule = RULES.get(key)
    return None if rule is None else rule(value)


def _ordered(a: str, b: str, strict: bool = False):
    def check(get) -> Optional[str]:
        x, y = get(a), get(b)
        if x is None or y is None or (x < y if strict else x <= y):
            return None
        return f"{a} ({x}) must be {'<' if strict else '<='} {b} ({y})"

    return check


def _some_branch(get) -> Optional[str]:
    if get("render.mesh") or get("render.volumetric"):
        return None
    return "render.mesh and render.volumetric are both false: nothing would be rendered or trained"


def _warp_features(get) -> Optional[str]:
    f = get("model.n_features_per_level")
    if get("model.backend") != "warp" or f in (1, 2, 4, 8):  # adele.ops.hashgrid_warp.SUPPORTED_F
        return None
    return f"model.n_features_per_level ({f}) must be 1, 2, 4 or 8 with model.backend=warp"


#: relations between fields, checked on the assembled configuration (``get("section.key")`` -> value)
CROSS_RULES = (
    _ordered("render.offset_samples_min", "render.offset_samples_max"),
    _ordered("render.rays_min", "render.rays_max"),
    _ordered("render.near", "render.far", strict=True),
    _ordered("train.anneal_start", "train.anneal_end"),
    _ordered("model.base_resolution", "model.max_resolution"),
    _ordered("model.env_base_resolution", "model.env_max_resolution"),
    _some_branch,
    _warp_features,
)


def check_config(get: Callable[[str], object]) -> Optional[str]:
    """The first violated relation of :data:`CROSS_RULES` as a message naming the keys, or None."""
    for rule in CROSS_RULES:
        msg = rule(get)
        if msg:
            return msg
    return None
