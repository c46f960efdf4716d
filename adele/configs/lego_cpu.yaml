# NeRF-synthetic lego on a CPU: a short schedule at reduced size (the paper setting is
# configs/nerf_synthetic.yaml on a GPU). Uses the shared 200x200 copy of the scene (100 train views,
# 20 val views used as the test split):
#   adele-train --config configs/lego_cpu.yaml --device cpu --out runs/lego_cpu \
#       data.path=../shared/data/nerf_synthetic_lego_200
base: nerf_synthetic.yaml
name: lego_cpu

data:
  path: ../shared/data/nerf_synthetic_lego_200
  downscale: 2              # 100x100
  max_train_views: null     # all 100 training views (the per-step cost does not depend on it)
  max_test_views: 4         # 4 of the 20 val views, evenly spaced (this copy has no test split)
  background: random        # training: fresh random background per image (test views: white)

model:
  log2_hashmap_size: 17
  n_levels: 12
  base_resolution: 16
  max_resolution: 512

grid:
  n_init: 30000
  cage_points: 1000
  rebuild_every: 50
  densify_start: 300
  densify_every: 150
  densify_until: 500        # densify at 300 and 450
  densify_fraction: 0.5
  max_points: 80000
  prune_start: 250
  prune_every: 300
  prune_until: 600          # prune at 250 and 550

render:
  occ_resolution: 48
  step_size: 0.006
  rays_init: 256
  rays_max: 1024
  target_samples: 12288

train:
  iterations: 1500
  joint_iterations: 600
  anneal_start: 150
  anneal_end: 600
  batch_images: 2
  grad_accum: 1
  lr_warmup: 100
  lr_final_factor: 0.1
  checkpoint_every: 500
  preview_every: 250
  log_every: 10

eval:
  chamfer_samples: 100000
