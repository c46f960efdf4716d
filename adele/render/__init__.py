"""Rendering: the two branches of ADELE's hybrid renderer, as functions of tensors and callables (no
training state; the trainer and the evaluation compose them).

- :mod:`adele.render.mesh`: the mesh branch -- rasterize the marching-tets mesh, interpolate positions and
  normals, depth-offset samples, shading, compositing, antialias (paper §3.3-3.4); and the vertex-colour
  renderer of the evaluation.
- :mod:`adele.render.neus`: NeuS volume rendering -- occupancy grid, ray march, alpha compositing, losses,
  dynamic ray batch (paper §3.3).
- :mod:`adele.render.volumetric`: the volumetric branch of a training step on top of it (training rays,
  their march and loss) and the volumetric-only training loop.

Conventions: docs/conventions.md.
"""
