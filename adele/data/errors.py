"""The dataset error classes (a module of their own: :mod:`adele.data.scene` and :mod:`adele.data.imageio`
both raise them, and neither imports the other for them)."""

from __future__ import annotations


class DatasetError(ValueError):
    """Malformed or inconsistent dataset; the message names the offending file (or key)."""


class MissingFileError(DatasetError, FileNotFoundError):
    """A file the dataset refers to (image, mask, camera file) does not exist."""
