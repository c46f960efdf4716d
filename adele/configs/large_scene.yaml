# Large / unbounded scenes (paper §4.5, App. B), Tanks-and-Temples-like COLMAP captures, on a GPU:
#   adele-train --config configs/large_scene.yaml --device cuda --out runs/tnt_barn \
#       data.path=/data/tnt/Barn model.base_mesh=/data/tnt/Barn/coarse_mesh.ply
# The paper's coarse geometry comes from VGGT depth + TSDF fusion; here the base SDF s0 is distilled from
# any coarse input mesh (model.base_mesh, in the dataset's coordinates: COLMAP/MVS/TSDF) or fused from
# per-view depth maps (model.base_depth=<dir of <image>.npy [+ <image>_conf.npy]>, voxel 0.02, 50 % most
# confident pixels). Without either, s0 = 0 (a warning); model.residual_sdf=false falls back to the sphere.
name: large_scene

data:
  format: colmap
  use_masks: false          # no object masks: the background is modelled
  test_every: 8

model:
  residual_sdf: true        # s = s0 + 0.1 s_res (randomly initialised residual hash grid)
  lambda_res: 0.1
  base_grid_resolution: 64  # static 64^3 grid of exact signed distances
  base_sign: winding
  tsdf_voxel: 0.02
  tsdf_keep_fraction: 0.5
  background_model: env     # 2D hash grid (12 levels, 16..338, F=2) + 1x64 MLP on the view direction
  env_levels: 12
  env_base_resolution: 16
  env_max_resolution: 338
  env_features: 2
  env_hidden: 64
  appearance: unisdf        # f_cam / f_ref (2x64) blended by w = sigmoid(f_w) (1x64), per sample
  app_hidden: 64
  app_layers: 2
  blend_hidden: 64
  blend_layers: 1
  embedding_dim: 16         # per-image appearance embeddings (NeRF-W); novel views use their mean
  embedding_novel: mean

grid:
  roi_from_cameras: true    # cube, side 1.5 x median camera distance to the mean camera position
  roi_scale: 1.5
  lr: 5.0e-4                # grid positions
  densify_start: 4000
  densify_every: 400        # >= 400 iterations between densification events
  densify_until: 8001       # densify at 4000, 4400, ..., 8000
  prune_start: 4000
  prune_every: 1000

train:
  iterations: 10000
  joint_iterations: 8000
  anneal_start: 4000        # lambda_mesh 0.5 -> 1, lambda_vol 0.5 -> 0 between 4k and 8k
  anneal_end: 8000
  lr: 0.005                 # all other network parameters
  lr_background: 0.05       # environment model
  lr_warmup: 1000           # linear warm-up of every learning rate over the first 1000 steps

eval:
  chamfer_crop: roi         # Chamfer only inside the ROI (when the dataset has gt_points.npy)
  crop_margin: 0.05
