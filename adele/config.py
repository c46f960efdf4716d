"""Typed configuration: YAML files in ``configs/`` -> nested dataclasses, with ``section.key=value``
overrides from the command line.

Sections: ``data``, ``model``, ``grid``, ``render``, ``train``, ``eval``. Defaults are the paper's
hyperparameters (ADELE, Appendix A) so that ``configs/*.yaml`` only state what differs.
Unknown keys fail with the closest valid key suggested (:class:`ConfigError`).
A YAML file may say ``base: other.yaml`` (path relative to itself) to inherit from another file.

The shipped configs live in the package (``adele/configs/*.yaml``; the checkout's ``configs/`` is a link
to it): a config name that is not an existing file -- ``demo``, ``demo.yaml`` or ``configs/demo.yaml`` --
resolves to the packaged file (:func:`resolve_config_path`), and so does a ``base:`` that is not a file
next to the YAML that names it.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import os
import typing
from dataclasses import dataclass, field
from typing import Any, Optional

import yaml

from .config_rules import check_config, check_field


class ConfigError(ValueError):
    """Bad configuration key or value; the message names the key (and the file when known)."""


@dataclass
class DataConfig:
    format: str = "synthetic"  # synthetic | blender | neus | colmap | nerfstudio
    path: Optional[str] = None  # dataset root (None for synthetic: generated into the run directory)
    downscale: float = 1.0  # image downscale factor (2 = half resolution); intrinsics scaled consistently
    background: str = "white"  # white | black | random (Blender RGBA compositing and render background)
    use_masks: bool = True
    max_train_views: Optional[int] = None  # subsample training views (CPU-sized runs)
    max_test_views: Optional[int] = None
    test_every: int = 8  # neus/colmap/nerfstudio formats: every k-th view is held out (0 = none)
    normalize: bool = True  # recentre/rescale scene (optical-axis intersection; nearest camera at 1)
    # synthetic (embedded demo scene)
    synthetic_views: int = 24
    synthetic_test_views: int = 4
    synthetic_width: int = 96
    synthetic_height: int = 96
    synthetic_seed: int = 0
    synthetic_gt_points: int = 200_000
    # COLMAP / nerfstudio: resample images of distorted cameras (SIMPLE_RADIAL, RADIAL, OPENCV, FULL_OPENCV) to pinhole
    undistort: bool = False
    # image / mask paths of the camera files may point outside data.path (../x.png, absolute paths)
    allow_outside_paths: bool = False


@dataclass
class ModelConfig:
    backend: str = "warp"  # hash grid back end: warp (Warp kernels, the fast path) | torch (pure-torch reference)
    # warp back end: recompute the hash grid's d(features)/dx in the backward instead of storing it for
    # every point that needs a position gradient (offset samples: 384 B less per sample at 16 levels x 2
    # features, identical results, slower backward); None = the kernel's per-device default
    hashgrid_regather: Optional[bool] = None
    bound: float = 0.6  # hash grid domain [-bound, bound]^3 (ROI)
    n_levels: int = 16
    n_features_per_level: int = 2
    log2_hashmap_size: int = 19
    base_resolution: int = 32
    max_resolution: int = 2048
    sdf_hidden: int = 64
    sdf_layers: int = 1
    geo_feat_dim: int = 15
    include_xyz: bool = True
    sphere_radius: float = 0.5
    color_hidden: int = 64
    color_layers: int = 2
    # mesh-branch shading (SDF feature MLP + colour MLP at the offset samples): float32, or bfloat16 under
    # torch.autocast (matmuls and activations in bf16, parameters and their gradients stay float32). At
    # the paper's scale on an H100 bf16 was slower (280 vs 268 ms per step) with less memory (17 vs 24 GB)
    shade_precision: str = "float32"
    sh_degree: int = 4  # spherical-harmonics encoding of the normal
    view_sh_degree: int = 4  # encoding of the view direction
    normals: str = "analytic"  # analytic | fd
    fd_eps: float = 1e-3
    inv_variance_init: float = 0.3  # NeuS: s = exp(10 * variance)
    offset_sigma_init: float = 50.0  # depth-offset sampling sharpness sigma (learnable)
    residual_sdf: bool = False
    lambda_res: float = 0.1
    # large scenes (paper App. B). Base SDF s0 of residual_sdf: an input mesh, or TSDF fusion of depth maps
    base_mesh: Optional[str] = None  # coarse mesh file (PLY/OBJ/...), relative paths also tried below data.path
    base_mesh_space: str = "original"  # original (dataset coordinates, mapped by the scene normalisation) | normalized
    base_depth: Optional[str] = None  # directory of <image>.npy depth maps (+ <image>_conf.npy) for TSDF fusion
    base_grid_resolution: int = 64
    base_sign: str = "winding"  # winding | parity
    tsdf_voxel: float = 0.02  # normalised units
    tsdf_trunc: Optional[float] = None  # None: 3 voxels
    tsdf_keep_fraction: float = 0.5  # most confident share of pixels kept per view
    # background: constant (data.background colour) | env (2D hash grid on the view direction + MLP)
    background_model: str = "constant"
    env_levels: int = 12
    env_features: int = 2
    env_log2_hashmap_size: int = 19
    env_base_resolution: int = 16
    env_max_resolution: int = 338
    env_hidden: int = 64
    env_up: tuple = (0.0, 0.0, 1.0)  # polar axis of the spherical mapping (normalised world space)
    # colour model: default (Eq. 1 colour MLP) | unisdf (f_cam / f_ref blended by f_w)
    appearance: str = "default"
    app_hidden: int = 64
    app_layers: int = 2
    blend_hidden: int = 64
    blend_layers: int = 1
    embedding_dim: int = 0  # per-image appearance embedding (NeRF-W), 0 = off
    embedding_novel: str = "mean"  # novel views: mean of the training embeddings | zero


@dataclass
class GridConfig:
    n_init: int = 250_000
    roi: str = "sphere"  # sphere | cube
    radius: float = 0.6
    cage_points: int = 2000  # fixed outer layer, sdf forced positive
    # Delaunay back end: auto (the Warp Delaunay on the GPU when training on CUDA, scipy on the CPU) | scipy |
    # tetgen | warp. Delaunay tets are unique for points in general position, so every back end gives the same
    # tets (tests/train/test_fast_defaults.py checks it on a trained grid), which the grid keeps in canonical
    # order: the same run whichever back end builds them; auto picks the fastest for the device
    backend: str = "auto"
    rebuild_every: int = 100
    background_rebuild: bool = False
    # Warp Delaunay only (backend warp, or auto on CUDA): rebuilds that only follow optimiser moves (vertex set
    # unchanged since the last triangulation) repair the previous tets incrementally on the Warp device instead
    # of a full triangulation (full fallback on failure; the repaired tets are certified Delaunay, so the same
    # tets); such rebuilds run synchronously even with background_rebuild
    repair: bool = True
    densify: bool = True
    densify_start: int = 2000
    densify_every: int = 200
    densify_until: int = 4500
    densify_fraction: float = 0.5
    max_points: int = 1_000_000
    grad_ema_decay: float = 0.9
    prune: bool = True
    prune_start: int = 2000
    prune_every: int = 500
    # apply each prune together with the next densification when one comes before the next prune: the
    # pruned vertices stay (unrendered, see TetGrid.prune) until then and one Delaunay rebuild replaces two
    prune_with_densify: bool = True
    lr: float = 1e-4  # learning rate of the grid vertex positions
    seed: int = 0
    # appended by the trainer (issue 8): last iteration (exclusive) at which pruning may run (None = no limit)
    prune_until: Optional[int] = None
    # large scenes: cube ROI centred at the mean camera position, side roi_scale x the median camera distance
    # to it (overrides roi / radius; tet grid, hash grids, occupancy grid and base SDF use it)
    roi_from_cameras: bool = False
    roi_scale: float = 1.5


@dataclass
class RenderConfig:
    mesh: bool = True  # mesh-based rendering branch (ablation: False = volumetric only + final MT)
    offset_sampling: bool = True  # ablation: False = N = 1 at the surface
    offset_samples_min: int = 1
    offset_samples_max: int = 3
    antialias: bool = True
    # recompute the mesh-branch shading (SDF feature + colour MLPs at the offset samples) in the backward
    # pass instead of storing its activations (torch.utils.checkpoint): less peak memory, more compute
    shade_checkpoint: bool = False
    # store the shading activations of at most this many offset samples per pass (train.pass_pixels) and
    # recompute the rest as shade_checkpoint does (0 = no limit): bounds the peak of steps covering unusually many pixels
    # (the initial sphere seen from a close camera); the same values either way
    shade_budget: int = 8_388_608
    near: float = 0.05
    far: float = 10.0
    # volumetric (NeuS) branch
    volumetric: bool = True  # ablation "no hybrid" sets False (mesh only)
    occ_resolution: int = 128
    occ_update_every: int = 16
    occ_threshold: float = 0.01
    max_samples_per_ray: int = 1280
    step_size: Optional[float] = None  # None: ROI diameter * sqrt(3) / 1024
    rays_init: int = 256
    rays_max: int = 8192
    rays_min: int = 64
    target_samples: int = 262_144
    cos_anneal_end: int = 0  # NeuS cosine annealing end iteration (0 = off)


@dataclass
class TrainConfig:
    iterations: int = 4500
    joint_iterations: int = 3000  # volumetric + mesh; then mesh only
    anneal_start: int = 1000
    anneal_end: int = 3000
    lambda_mesh_start: float = 0.5
    lambda_mesh_end: float = 1.0
    lambda_vol_start: float = 0.5
    lambda_vol_end: float = 0.0
    batch_images: int = 4
    grad_accum: int = 4
    # the micro-batches of one step are rendered together, as many at a time (a divisor of grad_accum) as keep
    # the images of one such pass at most this many pixels: the loss and its gradient are the micro-batches'
    # (each pass's loss is the mean of its micro-batches' losses, weighted by their number), computed with
    # fewer, larger launches; the random draws come in another order. 0 = one micro-batch at a time. The
    # default renders DTU's 4 x 4 images of 400x300 in one pass and those of 800x600 one micro-batch at a time
    pass_pixels: int = 2_000_000
    lr: float = 1e-2  # everything except grid positions
    lr_inv_variance: Optional[float] = None  # None: same as lr
    lr_offset_sigma: Optional[float] = None
    betas: tuple = (0.9, 0.99)
    weight_decay: float = 0.01
    lambda_photo: float = 10.0
    lambda_mask: float = 1.0
    lambda_eik: float = 0.1
    lambda_fairness: float = 0.0  # App. D triangle fairness (paper: 0.01 when used)
    seed: int = 0
    deterministic: bool = False
    # CUDA: float32 matmuls on TF32 tensor cores (torch.backends.cuda.matmul.allow_tf32; 10-bit mantissa
    # products, float32 accumulation), mostly the 64-wide shading MLPs. Set by the trainer for its process
    tf32: bool = False
    checkpoint_every: int = 500
    preview_every: int = 500
    # training previews (previews/iter_*.png) are rendered with their longer side scaled down to at most this
    # many pixels (0 = full size); the final ones of the evaluation stay full size
    preview_max_side: int = 800
    log_every: int = 50
    eval_every: int = 0  # 0: only at the end
    # appended by the trainer (issue 8): learning-rate schedule as instant-nsr-pl, which the paper builds on
    lr_warmup: int = 0  # linear warm-up of every lr from lr_warmup_start x over this many iterations (0 = off)
    lr_warmup_start: float = 0.01
    lr_final_factor: float = 1.0  # exponential decay to this multiple of the lr at the last iteration (1 = off)
    keep_checkpoints: int = 0  # newest checkpoints kept in <run>/checkpoints (0 = all, so adele-export can pick any)
    vertex_grad_clip: float = 100.0  # clip per-mesh-vertex gradient norms to this x their median (0 = off)
    lr_background: Optional[float] = None  # environment model (paper App. B: 0.05); None: same as lr
    lr_embedding: Optional[float] = None  # per-image appearance embeddings; None: same as lr
    # issue 36: live web viewer (adele.view, needs the [viewer] extra) served during training on 127.0.0.1
    viewer: bool = False
    viewer_every: int = 100  # send the current mesh to the viewer every this many iterations
    viewer_port: int = 8080  # first port tried (the next free one is taken when it is busy)
    viewer_host: str = "127.0.0.1"  # bind address; 0.0.0.0 exposes the viewer to the network
    # experiment logger: none | tensorboard | wandb (extras [tensorboard] / [wandb]): the log_every scalars, test
    # PSNR (eval_every), the previews and the final metrics (adele.train.loggers)
    logger: str = "none"


@dataclass
class EvalConfig:
    chamfer_samples: int = 200_000
    fscore_threshold: float = 0.01  # normalised scene units (object radius ~0.5)
    visibility_filter: bool = False  # App. C: drop triangles seen in <= 1 view
    cull_unseen: bool = False  # ORB-style: drop triangles seen in no view
    albedo_directions: int = 32
    render_scale: float = 1.0
    # appended by the trainer (issue 8): extra image metrics (psnr_ss / ssim_ss) of the native renderer
    # at supersample x the resolution, box-filtered down (the GT of the demo scene is supersampled); 1 = off
    supersample: int = 3
    chamfer_crop: str = "none"  # none | roi: Chamfer of the mesh and GT points inside the ROI shrunk by crop_margin
    crop_margin: float = 0.05
    # ground-truth mesh in the dataset's own frame (relative paths also tried below data.path); None: data.path/
    # gt_mesh.ply when it exists. Scored in that frame (adele.eval.gt_mesh), F-score at gt_mesh_fscore world units
    gt_mesh: Optional[str] = None
    gt_mesh_fscore: float = 0.005
    # extract the final mesh by marching tets on a dense n^3 lattice over the ROI instead of the tet grid (0 = the
    # tet grid): for runs whose grid never adapted, e.g. the NeuS-only ablation (adele.eval.dense)
    dense_extraction: int = 0


@dataclass
class Config:
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    grid: GridConfig = field(default_factory=GridConfig)
    render: RenderConfig = field(default_factory=RenderConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    name: str = "adele"


SECTIONS = ("data", "model", "grid", "render", "train", "eval")


def _suggest(key: str, options) -> str:
    close = difflib.get_close_matches(key, list(options), n=1, cutoff=0.5)
    return f"; did you mean {close[0]!r}?" if close else f"; valid keys: {', '.join(sorted(options))}"


def _coerce(value: Any, typ, where: str):
    """Convert ``value`` (YAML scalar or CLI string) to the dataclass field type ``typ``."""
    origin = typing.get_origin(typ)
    args = typing.get_args(typ)
    if origin is typing.Union:  # Optional[T]
        if value is None or (isinstance(value, str) and value.lower() in ("none", "null", "~")):
            return None
        inner = [a for a in args if a is not type(None)][0]
        return _coerce(value, inner, where)
    if typ is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "1", "yes", "on"):
            return True
        if isinstance(value, str) and value.lower() in ("false", "0", "no", "off"):
            return False
        if isinstance(value, int) and value in (0, 1):
            return bool(value)
        raise ConfigError(f"{where}: expected true/false, got {value!r}")
    if typ is int:
        if isinstance(value, bool):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        try:
            f = float(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{where}: expected an integer, got {value!r}") from None
        if not math.isfinite(f) or f != int(f):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return int(f)
    if typ is float:
        try:
            return float(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{where}: expected a number, got {value!r}") from None
    if typ is str:
        if not isinstance(value, (str, int, float)):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return str(value)
    if typ is tuple or origin is tuple:
        if isinstance(value, str):
            value = yaml.safe_load(value)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        try:
            return tuple(float(v) for v in value)
        except (TypeError, ValueError):
            raise ConfigError(f"{where}: expected a list of numbers, got {value!r}") from None
    return value


def _field_types(cls):
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


def apply_dict(cfg: Config, d: dict, source: str = "<dict>") -> Config:
    """Merge nested dict ``d`` into ``cfg`` in place, validating keys and types."""
    if not isinstance(d, dict):
        raise ConfigError(f"{source}: top level must be a mapping, got {type(d).__name__}")
    top = _field_types(Config)
    for sec, val in d.items():
        if sec == "base":
            continue
        if sec not in top:
            raise ConfigError(f"{source}: unknown config section {sec!r}{_suggest(sec, top)}")
        if sec not in SECTIONS:
            setattr(cfg, sec, _checked(sec, _coerce(val, top[sec], f"{source}: {sec}"), source))
            continue
        if val is None:
            continue
        if not isinstance(val, dict):
            raise ConfigError(f"{source}: section {sec!r} must be a mapping")
        obj = getattr(cfg, sec)
        types = _field_types(type(obj))
        for k, v in val.items():
            if k not in types:
                raise ConfigError(f"{source}: unknown key {sec}.{k}{_suggest(k, types)}")
            setattr(obj, k, _checked(f"{sec}.{k}", _coerce(v, types[k], f"{source}: {sec}.{k}"), source))
    return cfg


def _checked(key: str, value, source: str):
    """``value`` if it satisfies the rule of ``key`` (:data:`adele.config_rules.RULES`), else ConfigError."""
    msg = check_field(key, value)
    if msg:
        raise ConfigError(f"{source}: {key}: {msg}")
    return value


CONFIG_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "configs")  # packaged configs


def packaged_configs() -> dict:
    """{name: path} of the packaged configs (``adele/configs/*.yaml``), sorted by name."""
    if not os.path.isdir(CONFIG_DIR):
        return {}
    names = sorted(f for f in os.listdir(CONFIG_DIR) if f.endswith(".yaml") and not f.startswith("."))
    return {f[: -len(".yaml")]: os.path.join(CONFIG_DIR, f) for f in names}


def resolve_config_path(name: str, relative_to: Optional[str] = None) -> str:
    """The config file ``name`` means: an existing file (relative to the directory ``relative_to`` when
    given, else to the working directory) wins; otherwise a packaged config named ``name`` (``demo``,
    ``demo.yaml``, ``configs/demo.yaml``). Raises :class:`ConfigError` naming both when neither exists."""
    path = os.path.abspath(os.path.join(relative_to, name) if relative_to else name)
    if os.path.isfile(path):
        return path
    parent, base = os.path.split(os.path.normpath(str(name)))
    stem = base[: -len(".yaml")] if base.endswith(".yaml") else base
    cfgs = packaged_configs()
    if parent in ("", "configs") and stem in cfgs:
        return cfgs[stem]
    raise ConfigError(f"config file not found: {path} (nor a packaged config of that name; packaged: "
                      f"{', '.join(cfgs) or 'none'}; adele-train --list-configs)")


def load_yaml(path: str, cfg: Optional[Config] = None, _seen=None) -> Config:
    """Load YAML ``path`` (following ``base:`` inheritance) on top of ``cfg`` (default: paper defaults).
    ``path`` may name a packaged config (:func:`resolve_config_path`)."""
    cfg = cfg if cfg is not None else Config()
    _seen = _seen or set()
    path = resolve_config_path(path)
    if os.path.realpath(path) in _seen:
        raise ConfigError(f"{path}: circular 'base:' inheritance")
    _seen.add(os.path.realpath(path))
    with open(path, encoding="utf-8") as f:
        try:
            d = yaml.safe_load(f) or {}
        except yaml.YAMLError as e:
            raise ConfigError(f"{path}: invalid YAML: {e}") from None
        except UnicodeDecodeError:
            raise ConfigError(f"{path}: not a text (UTF-8 YAML) file") from None
    if isinstance(d, dict) and d.get("base"):
        if not isinstance(d["base"], str):
            raise ConfigError(f"{path}: base: expected a file name, got {d['base']!r}")
        try:
            base = resolve_config_path(d["base"], relative_to=os.path.dirname(path))
        except ConfigError as e:
            raise ConfigError(f"{path}: base: {e}") from None
        load_yaml(base, cfg, _seen)
    return apply_dict(cfg, d, source=path)


def apply_overrides(cfg: Config, overrides) -> Config:
    """Apply CLI overrides ``["section.key=value", ...]`` (values parsed as YAML scalars)."""
    for item in overrides or []:
        if "=" not in item:
            raise ConfigError(f"override {item!r}: expected section.key=value")
        key, raw = item.split("=", 1)
        parts = key.strip().split(".")
        if len(parts) == 1 and parts[0] == "name":
            apply_dict(cfg, {"name": raw}, source=f"override {item!r}")
            continue
        if len(parts) != 2:
            raise ConfigError(f"override {item!r}: expected section.key=value (e.g. train.iterations=100)")
        sec, k = parts
        try:
            val = yaml.safe_load(raw) if raw.strip() != "" else ""
        except yaml.YAMLError:
            val = raw
        apply_dict(cfg, {sec: {k: val}}, source=f"override {item!r}")
    return cfg


def load_config(path: Optional[str] = None, overrides=None) -> Config:
    """Paper defaults <- YAML file (optional) <- CLI overrides; then the relations between fields
    (:data:`adele.config_rules.CROSS_RULES`)."""
    cfg = load_yaml(path) if path else Config()
    cfg = apply_overrides(cfg, overrides)
    msg = check_config(lambda key: getattr(getattr(cfg, key.split(".")[0]), key.split(".")[1]))
    if msg:
        raise ConfigError(f"{path or 'defaults'}{' + overrides' if overrides else ''}: {msg}")
    return cfg


def to_dict(cfg: Config) -> dict:
    d = dataclasses.asdict(cfg)
    for sec in SECTIONS:  # tuples (train.betas, model.env_up) as YAML lists
        for k, v in d[sec].items():
            if isinstance(v, tuple):
                d[sec][k] = list(v)
    return d


def save_config(cfg: Config, path: str) -> None:
    """Write the resolved config as YAML (loadable again with :func:`load_yaml`)."""
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        yaml.safe_dump(to_dict(cfg), f, sort_keys=False)
    os.replace(tmp, path)
