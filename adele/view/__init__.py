"""Web viewer for adele runs, built on viser (the ``[viewer]`` extra).

- :mod:`adele.view.snapshot`: a mesh with its albedo and normals, copied to host memory.
- :mod:`adele.view.server`: the viser scene and GUI (mesh, training-camera frustums, checkpoint slider,
  test image beside its render), fed by a *source* of snapshots.
- :mod:`adele.view.run_source`: the source of a finished run directory (one snapshot per checkpoint).
- :mod:`adele.view.live`: the source fed by a training run (``train.viewer=true``).
- :mod:`adele.view.cli`: ``adele-view RUN``.
"""


def require_viser():
    """The viser module, or ImportError with the install hint."""
    try:
        import viser
    except ImportError:
        raise ImportError("the viewer needs viser: pip install 'adele[viewer]'") from None
    return viser
