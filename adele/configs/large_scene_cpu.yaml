# Large-scene pipeline on a CPU: the synthetic unbounded scene (adele.data.synthetic_unbounded: an object
# on a ground slab in a textured distant environment, cameras all around, a coarse noisy base mesh made
# from the GT by decimation and noise), small images, the App. B schedule scaled 10x down.
#   python -m adele.data.synthetic_unbounded runs/unbounded_scene
#   adele-train --config configs/large_scene_cpu.yaml --device cpu --out runs/large_cpu \
#       data.path=runs/unbounded_scene
# Without base-SDF initialisation (sphere init of the object pipeline, radius 0.5/0.6 of the ROI half side):
#   adele-train ... model.residual_sdf=false
base: large_scene.yaml
name: large_scene_cpu

data:
  max_test_views: 5

model:
  base_mesh: base_mesh.ply  # relative to data.path (written by the generator)
  log2_hashmap_size: 16
  n_levels: 12
  base_resolution: 16
  max_resolution: 256
  env_log2_hashmap_size: 17
  sphere_radius: 0.65       # only used with model.residual_sdf=false

grid:
  n_init: 20000
  cage_points: 1500
  rebuild_every: 50
  densify_start: 400
  densify_every: 200        # (the paper's minimum spacing of 400 scaled down is 40; three events keep a run
  densify_until: 801        #  under ~15 min on 2 CPU cores) 400, 600, 800
  max_points: 45000
  prune_start: 400
  prune_every: 100

render:
  occ_resolution: 32
  step_size: 0.008
  rays_init: 256
  rays_max: 1024
  target_samples: 8192

train:
  iterations: 1000
  joint_iterations: 800
  anneal_start: 400
  anneal_end: 800
  batch_images: 2
  grad_accum: 1
  lr_warmup: 100
  checkpoint_every: 250
  preview_every: 250
  log_every: 10

eval:
  chamfer_samples: 200000
