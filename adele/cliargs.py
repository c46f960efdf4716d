"""Checks of the file and directory arguments of adele's console scripts, made before any work starts.

Each check returns an error message naming the option and the path (``None`` when the argument is
fine), for the script to print and exit with status 2. Nothing here creates or changes a file.
"""

from __future__ import annotations

import os
from typing import Optional


def nearest_existing(path: str) -> str:
    """The nearest existing ancestor of ``path`` (where creating it would start)."""
    p = os.path.dirname(os.path.abspath(path))
    while not os.path.exists(p):
        parent = os.path.dirname(p)
        if parent == p:
            break
        p = parent
    return p


def output_file(path: str, option: str, make_parents: bool = False) -> Optional[str]:
    """``path`` can be written as a file: not a directory, its directory exists (or, with
    ``make_parents``, can be created) and is writable."""
    if os.path.isdir(path):
        return f"{option}: {path} is a directory, expected a file name"
    d = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(d):
        if not make_parents:
            return f"{option}: directory {d} does not exist (for {path})"
        d = nearest_existing(path)
        if not os.path.isdir(d):
            return f"{option}: cannot create a directory for {path}: {d} is not a directory"
    if not os.access(d, os.W_OK | os.X_OK):
        return f"{option}: directory {d} is not writable (for {path})"
    return None


def input_file(path: str, option: str) -> Optional[str]:
    """``path`` is an existing, non-empty, readable regular file."""
    if not os.path.exists(path):
        return f"{option}: file not found: {path}"
    if not os.path.isfile(path):
        return f"{option}: {path} is not a file"
    if os.path.getsize(path) == 0:
        return f"{option}: {path} is empty"
    if not os.access(path, os.R_OK):
        return f"{option}: {path} is not readable"
    return None


def input_dir(path: str, option: str) -> Optional[str]:
    """``path`` is an existing directory."""
    if not os.path.exists(path):
        return f"{option}: directory not found: {path}"
    if not os.path.isdir(path):
        return f"{option}: {path} is not a directory"
    return None
