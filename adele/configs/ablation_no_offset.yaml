# Ablation "w/o depth-offset sampling": N = 1 colour sample per pixel, at the surface.
#   adele-train --config configs/ablation_no_offset.yaml --device cpu --out runs/abl_no_offset
base: demo.yaml
name: ablation_no_offset
render:
  offset_sampling: false
