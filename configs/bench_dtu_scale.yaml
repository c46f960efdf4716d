# Paper-scale benchmark (issue: paper-scale performance on one GPU): the embedded synthetic scene rendered
# at DTU scale (49 views at 1600x1200 with masks, generated on the fly -- no dataset transfer) and the
# paper's full schedule (App. A defaults: 250k initial points densified up to 1M, 4500 iterations,
# 4 images per batch x 4 accumulation steps, hybrid NeuS branch until 3000).
#   adele-train --config configs/bench_dtu_scale.yaml --device cuda --out runs/bench_dtu
#   adele-profile --config configs/bench_dtu_scale.yaml --device cuda --steps 20
# Small-batch variant of the paper's memory table: add train.batch_images=1 (accumulation stays 4).
name: bench_dtu_scale

data:
  format: synthetic
  synthetic_views: 49
  synthetic_test_views: 4
  synthetic_width: 1600
  synthetic_height: 1200
  synthetic_seed: 0
  synthetic_gt_points: 500000
  use_masks: true

grid:
  backend: auto          # tetgen when installed (~9x faster than scipy at 1M points), else scipy
  background_rebuild: true

model:
  backend: warp            # Warp hash-grid kernels (README "Performance": ~2x faster step, 2.4x less memory on an H100)
