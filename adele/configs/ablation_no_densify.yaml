# Ablation "w/o densification": the tet grid keeps its initial points (pruning and Delaunay rebuilds
# of the moving points still run).
#   adele-train --config configs/ablation_no_densify.yaml --device cpu --out runs/abl_no_densify
base: demo.yaml
name: ablation_no_densify
grid:
  densify: false
