# Ablation "w/o mesh-based rendering": the NeuS volumetric branch only for the whole schedule; the
# mesh is extracted by marching tets on the (static) tet grid at the end.
#   adele-train --config configs/ablation_no_mesh.yaml --device cpu --out runs/abl_no_mesh
base: demo.yaml
name: ablation_no_mesh
render:
  mesh: false
