# DTU in NeuS/IDR format (cameras_sphere.npz, image/, mask/), paper settings (ADELE App. A) on a GPU:
#   adele-train --config configs/dtu.yaml --device cuda data.path=/path/to/DTU/dtu_scan24
# All hyperparameters not listed are the paper's defaults in adele/config.py.
# Standard protocol: all views are used for training (test_every: 0); set data.test_every=8 to hold
# out every 8th view for novel-view metrics. Chamfer distance uses the official DTU evaluation in
# DTU world coordinates (Scene.normalization maps them to the normalised frame); App. C
# visibility filtering (triangles seen in <= 1 view are dropped) is on.
name: dtu

data:
  format: neus
  path: data/DTU/dtu_scan24        # override with data.path=...
  use_masks: true
  background: white                # images are composited on this colour through the masks
  test_every: 0

eval:
  visibility_filter: true
