# BlendedMVS (low-res set, NeuS format: cameras_sphere.npz, image/, mask/), paper settings
# (ADELE App. A) on a GPU:
#   adele-train --config configs/bmvs.yaml --device cuda data.path=/path/to/BlendedMVS/bmvs_bear
# All hyperparameters not listed are the paper's defaults in adele/config.py.
# All views train (test_every: 0); Chamfer distance against the dataset's reference geometry.
name: bmvs

data:
  format: neus
  path: data/BlendedMVS/bmvs_bear  # override with data.path=...
  use_masks: true
  background: white
  test_every: 0
