# Paper-scale benchmark: the embedded synthetic scene rendered at DTU scale (49 views at 1600x1200 with
# masks, generated on the fly -- no dataset transfer) and the paper's full schedule (App. A defaults: 250k
# initial points densified up to 1M, 4500 iterations, 4 images per batch x 4 accumulation steps, hybrid
# NeuS branch until 3000). Everything else is the default path users get (adele/config.py): Warp hash
# grid, Warp Delaunay with repair on CUDA, prune-with-densify, back-face culling, shade budget.
#   adele-train --config configs/bench_dtu_scale.yaml --device cuda --out runs/bench_dtu
#   adele-profile --config configs/bench_dtu_scale.yaml --device cuda --steps 20
# Small-batch variant of the paper's memory table: add train.batch_images=1 (accumulation stays 4).
# A run longer than a job's time limit: --max-minutes M, then --resume --out RUN_DIR.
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

model:
  # recompute the hash grid's d(features)/dx in the backward instead of storing it per offset sample
  # (384 B less per sample, identical results, a slower backward): the mesh-only phase's peak memory is
  # mostly the shading activations of 4 x 1600x1200 pixels x up to 3 samples
  hashgrid_regather: true
