# Ground-truth geometry on a GPU: the 400x400 meshgt scenes in the shared data (cow_400 watertight,
# teapot_400 open; 100 train / 20 test views, gt_mesh.ply in the cameras' frame), scored against that mesh
# in its own frame (metrics.json "gt_mesh": Chamfer, accuracy, completeness, F-score at 0.005 world units):
#   adele-train --config configs/meshgt.yaml --device cuda --out runs/cow_400 data.path=/data/meshgt/cow_400
# The paper's model (App. A defaults: 250k points densified up to 1M, hash grid 2^19 x 16 levels) on a
# schedule of 3000 iterations with one micro-batch of 4 images per step; NeuS-only counterpart:
# configs/meshgt_neus.yaml.
base: nerf_synthetic.yaml
name: meshgt

data:
  path: ../shared/data/meshgt/cow_400
  background: random        # training: fresh random background per image (test views: white)

grid:
  densify_start: 1400
  densify_every: 200
  densify_until: 3000       # densify at 1400, 1600, ..., 2800
  prune_start: 1400
  prune_every: 400

train:
  iterations: 3000
  joint_iterations: 2000
  anneal_start: 700
  anneal_end: 2000
  batch_images: 4
  grad_accum: 1
  keep_checkpoints: 1
