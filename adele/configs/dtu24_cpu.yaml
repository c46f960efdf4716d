# DTU scan 24 on a CPU: a short schedule at reduced size (the paper setting is configs/dtu.yaml on a
# GPU). Uses the shared 400x300 copy of the scan, downscaled 4x to 100x75, every 8th view held out
# for PSNR. Chamfer distance needs the official DTU ground truth (adele-eval --dtu-gt-dir):
#   adele-train --config configs/dtu24_cpu.yaml --device cpu --out runs/dtu24_cpu \
#       data.path=../shared/data/dtu_scan24_400x300
base: dtu.yaml
name: dtu24_cpu

data:
  path: ../shared/data/dtu_scan24_400x300
  downscale: 4              # 100x75
  test_every: 8
  max_test_views: 4
  background: random        # training: fresh random background per image through the masks (test: white)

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
  densify_until: 500
  densify_fraction: 0.5
  max_points: 80000
  prune_start: 250
  prune_every: 300
  prune_until: 600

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
