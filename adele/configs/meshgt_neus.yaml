# NeuS-only counterpart of meshgt.yaml (the same schedule and budget, the volumetric branch alone); its mesh is
# extracted by marching tets on a 128^3 lattice (2,097,152 points, more than the 1,000,000 of meshgt.yaml's
# final grid) instead of the static initial grid:
#   adele-train --config configs/meshgt_neus.yaml --device cuda --out runs/cow_400_neus data.path=...
base: meshgt.yaml
name: meshgt_neus

render:
  mesh: false

eval:
  dense_extraction: 128
