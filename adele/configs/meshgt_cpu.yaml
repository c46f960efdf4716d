# Ground-truth geometry on a CPU: Blender-format renders of a known mesh (the meshgt scenes in the shared
# data: cow_100 watertight, teapot_100 open; 100x100, 40 train / 10 test views, gt_mesh.ply in the cameras'
# frame), scored against that mesh in its own frame (metrics.json "gt_mesh": Chamfer, accuracy,
# completeness, F-score at 0.005 world units, objects of bounding radius 0.5):
#   adele-train --config configs/meshgt_cpu.yaml --device cpu --out runs/cow_100 \
#       data.path=../shared/data/meshgt/cow_100
# The NeuS-only comparison with the same budget (mesh extracted on a dense lattice):
#   adele-train --config configs/meshgt_cpu_neus.yaml --device cpu --out runs/cow_100_neus data.path=...
base: nerf_synthetic.yaml
name: meshgt_cpu

data:
  path: ../shared/data/meshgt/cow_100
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
  densify_until: 700        # densify at 300, 450 and 600
  densify_fraction: 0.5
  max_points: 80000
  prune_start: 250
  prune_every: 300
  prune_until: 600          # prune at 250 and 550, each applied with the next densification (the grid refills)

render:
  occ_resolution: 48
  step_size: 0.006
  rays_init: 256
  rays_max: 1024
  target_samples: 12288

train:
  iterations: 3000          # cow_100, 2-core CPU: 1500 gave Chamfer 0.0028 / 25.8 dB, 3000 give 0.0025 / 26.9 dB
  joint_iterations: 600
  anneal_start: 150
  anneal_end: 600
  batch_images: 4           # 2 per step gave Chamfer 0.0042 / PSNR 24.8 dB (1500 iterations)
  grad_accum: 1
  lr_warmup: 100
  lr_final_factor: 0.1
  checkpoint_every: 500
  preview_every: 250
  log_every: 10

eval:
  chamfer_samples: 200000
