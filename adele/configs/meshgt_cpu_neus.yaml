# NeuS-only counterpart of meshgt_cpu.yaml (the same schedule and budget, the volumetric branch alone, as the
# ablation "w/o mesh-based rendering"); its mesh is extracted by marching tets on a 128^3 lattice (2.1M
# points, more than the 80,000 allowed in meshgt_cpu.yaml's grid) instead of the static initial grid:
#   adele-train --config configs/meshgt_cpu_neus.yaml --device cpu --out runs/cow_100_neus \
#       data.path=../shared/data/meshgt/cow_100
base: meshgt_cpu.yaml
name: meshgt_cpu_neus

render:
  mesh: false

eval:
  dense_extraction: 128
