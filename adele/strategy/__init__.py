"""The refinement policy of the adaptive tet grid: when and how it is densified, pruned and rebuilt.

- :mod:`adele.strategy.schedule`: when (:class:`GridSchedule`, from ``grid.*``).
- :mod:`adele.strategy.refine`: how -- densify, prune, the deferred prune, the visibility and gradient
  statistics (on the grid's per-vertex buffers).
- :mod:`adele.strategy.grid_strategy`: :class:`GridStrategy`, the hooks the trainer calls.

The grid itself (:class:`adele.model.tetgrid.TetGrid`) is the geometry: points, cage, tets, Delaunay
triangulation and repair, and the mechanics of inserting and removing points.
"""

from .grid_strategy import GridStrategy
from .schedule import GridSchedule, is_scheduled

__all__ = ["GridStrategy", "GridSchedule", "is_scheduled"]
