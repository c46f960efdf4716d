"""adele: watertight mesh reconstruction from posed images (ADELE, SIGGRAPH Asia 2026).

Coordinate conventions are written down once in ``docs/conventions.md`` and implemented in
:mod:`adele.cameras`; every kernel docstring cites that file.
"""

__version__ = "0.1.0"
