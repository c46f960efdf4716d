# Paper-scale benchmark (issue: paper-scale performance on one GPU): the embedded synthetic scene rendered
# at DTU scale (49 views at 1600x1200 with masks, generated on the fly -- no dataset transfer) and the
# paper's full schedule (App. A defaults: 250k initial points densified up to 1M, 4500 iterations,
# 4 images per batch x 4 accumulation steps, hybrid NeuS branch until 3000).
#   adele-train --config configs/bench_dtu_scale.yaml --device cuda --out runs/bench_dtu
#   adele-profile --config configs/bench_dtu_scale.yaml --device cuda --steps 20
# Small-batch variant of the paper's memory table: add train.batch_images=1 (accumulation stays 4).
# A run longer than a job's time limit: --max-minutes M, then --resume --out RUN_DIR.
# On a CPU-only machine use grid.backend=auto (tetgen / scipy) instead of the Warp Delaunay.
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
  # Warp Delaunay on the GPU, repairing the previous tets after optimiser moves (the H100 run in the
  # README "Performance": 0.02-0.15 s per repair, 0.6-2.6 s per full build at 250k-1M points)
  backend: warp
  repair: true
  # each prune (2000, 2500, ... 4000) only marks its vertices; the densification 200 iterations later
  # removes them and inserts in one update, so one full Delaunay build follows instead of two (the H100
  # run in docs/performance.md, fourteenth round: full builds of 2.4-3.9 s after each prune and each refill
  # at ~1M points; the scheduled rebuild at the prune is then a repair, 1.1-1.3 s). On in the seventeenth
  # round's H100 run (795 s in all, docs/performance.md); its own saving not A/B-timed on a GPU
  prune_with_densify: true

model:
  backend: warp            # Warp hash-grid kernels (README "Performance": ~2x faster step, 2.4x less memory on an H100)
  # recompute the hash grid's d(features)/dx in the backward instead of storing it per offset sample
  # (384 B less per sample, identical results, a slower backward): the mesh-only phase's peak memory is
  # mostly the shading activations of 4 x 1600x1200 pixels x up to 3 samples
  hashgrid_regather: true

train:
  # TF32 tensor-core matmuls (float32 accumulation) for the 64-wide MLPs: H100, one call at commit 30ccab6,
  # hybrid step at iteration 150: 255 -> 242 ms (README "Performance", sixth round)
  tf32: true

render:
  # keep the shading activations of at most 2^23 offset samples per micro-batch, recompute the rest in the
  # backward pass: the first steps' sphere (radius 0.5 seen from distance 1) covers 81% of every view, ~4x the
  # object's ~21%, and set the run's peak (26.4 GiB by iteration 50 on the H100); later steps stay below it
  shade_budget: 8388608
  # skip back-facing triangles when rasterizing training views: the cameras (distance 1) are outside the
  # grid (ROI radius 0.6), so the closed mesh's back faces are never visible (a CPU test gives identical
  # steps); CPU, bench_raster 1.3M triangles at 512x512: rasterize 444-498 -> 261-290 ms; on in the GPU runs
  # since the seventh round, not A/B-timed on a GPU
  cull_backfaces: true
  # queue each micro-batch's NeuS ray march before its mesh shading (hybrid phase), so the march's host read
  # does not drain the GPU queue; changes only the order of the random draws. On in the
  # thirteenth, fourteenth and seventeenth rounds' GPU runs, not A/B-timed on a GPU
  overlap_volumetric_march: true
