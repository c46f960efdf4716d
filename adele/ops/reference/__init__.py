"""Float64 references of the ops, one module per op, named after it (tests and benchmarks).

Each is slow and obviously correct -- brute force, Python loops or plain torch ops, differentiable by
torch autograd where the op is -- and states the op's definition; the tests compare every Warp kernel's
values and gradients against it (and against finite differences). Where a definition has tables, the op
takes them from here (marching tets' case table, the hash grid's level layout, the SH constants).

- :mod:`.rasterize`, :mod:`.interpolate`, :mod:`.antialias`: the nvdiffrast-compatible raster stack;
- :mod:`.marching_tets`, :mod:`.offset_sampling`, :mod:`.occupancy`, :mod:`.sh_encode`,
  :mod:`.softplus_grad`, :mod:`.hashgrid`;
- :mod:`.neus`: the NeuS alpha and compositing of :mod:`adele.model.neus` (torch ops, no kernel of their own).
"""
