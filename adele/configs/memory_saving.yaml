# Memory-saving variant (ADELE App. E): 1 image per batch with gradient accumulation over 4 batches
# (the paper's full model uses 4 images x 4). Combine with a dataset config through --config of this
# file and data.* overrides, e.g. on DTU:
#   adele-train --config configs/memory_saving.yaml --device cuda data.path=/data/DTU/dtu_scan24
# The micro-batches render one at a time, whatever the image size (train.pass_pixels: 0): rendering
# them together would bring back the memory this variant saves.
base: dtu.yaml
name: dtu_memory_saving
train:
  batch_images: 1
  grad_accum: 4
  pass_pixels: 0
