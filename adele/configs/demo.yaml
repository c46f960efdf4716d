# Demo: the embedded synthetic scene (adele.data.synthetic), sized for a 2-core CPU in under 5 minutes.
#   adele-train --config configs/demo.yaml --device cpu --out runs/demo
# Everything not listed here is the paper's default (adele/config.py, ADELE App. A); the schedule is
# the paper's shape compressed: hybrid (mesh + NeuS) phase with the volumetric weight annealed to 0,
# two densifications during the joint phase, prunings before and after them, then mesh-only
# refinement.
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
  max_resolution: 256
  sphere_radius: 0.45      # initial sphere slightly smaller than the paper's 0.5 (less overdraw early)

grid:
  n_init: 6000             # coarse start; densification adds points where the gradients are
  cage_points: 500
  rebuild_every: 50
  densify_start: 250
  densify_every: 100
  densify_until: 400       # densify at 250 and 350
  densify_fraction: 0.5
  max_points: 40000
  prune_start: 200
  prune_every: 250
  prune_until: 500         # prune at 200 (after the shape has formed) and 450 (after the joint phase)

render:
  occ_resolution: 32
  step_size: 0.008
  rays_init: 256
  rays_max: 1024
  target_samples: 8192

train:
  iterations: 1000
  joint_iterations: 400
  anneal_start: 100
  anneal_end: 400
  batch_images: 2
  grad_accum: 1
  lr_warmup: 100
  lr_final_factor: 0.1
  checkpoint_every: 250
  preview_every: 250
  log_every: 10

eval:
  chamfer_samples: 200000
