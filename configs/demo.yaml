# Demo: the embedded synthetic scene (adele.data.synthetic), sized for a CPU in a few minutes.
#   adele-train --config configs/demo.yaml --device cpu --out runs/demo
# Everything not listed here is the paper's default (adele/config.py, ADELE App. A).
# The sizes below are a first guess for CPU; they are meant to be tuned with the trainer.
name: demo

data:
  format: synthetic
  synthetic_views: 24
  synthetic_test_views: 4
  synthetic_width: 96
  synthetic_height: 96
  synthetic_seed: 0
  synthetic_gt_points: 200000
  background: white

model:
  log2_hashmap_size: 16
  n_levels: 12
  base_resolution: 16
  max_resolution: 512

grid:
  n_init: 30000
  cage_points: 1000
  rebuild_every: 50
  densify_start: 300
  densify_every: 50
  densify_until: 450
  max_points: 60000
  prune_start: 300
  prune_every: 100

render:
  occ_resolution: 64
  rays_init: 256
  rays_max: 2048
  target_samples: 65536

train:
  iterations: 500
  joint_iterations: 350
  anneal_start: 100
  anneal_end: 350
  batch_images: 2
  grad_accum: 1
  checkpoint_every: 250
  preview_every: 100
  log_every: 10

eval:
  chamfer_samples: 100000
