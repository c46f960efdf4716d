# NeuS-only counterpart of meshgt_cpu.yaml (the same schedule and budget, the volumetric branch alone, as the
# ablation "w/o mesh-based rendering"); its mesh is extracted by marching tets on a 64^3 lattice (262,144
# points, more than the 80,000 of meshgt_cpu.yaml's final grid) instead of the static initial grid:
#   adele-train --config configs/meshgt_cpu_neus.yaml --device cpu --out runs/cow_100_neus \
#       data.path=../shared/data/meshgt/cow_100
base: meshgt_cpu.yaml
name: meshgt_cpu_neus

render:
  mesh: false

eval:
  dense_extraction: 64
