# Ablation "w/o hybrid training": mesh-based rendering only (no volumetric branch at any time).
#   adele-train --config configs/ablation_no_hybrid.yaml --device cpu --out runs/abl_no_hybrid
base: demo.yaml
name: ablation_no_hybrid
render:
  volumetric: false
