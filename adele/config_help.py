"""Human-readable views of the config system: ``adele-train --list-configs`` and ``--show-config``.

The help text of every field is the comment written next to it in ``adele/config.py`` (the trailing
``# ...`` on its line, and the ``#`` lines directly above it), read from the module's source with
:mod:`ast` and :mod:`tokenize`, so the dataclasses stay the one place where fields are documented.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import io
import tokenize
from typing import Optional

import yaml

from . import config as C


@dataclasses.dataclass
class FieldHelp:
    """Comments of one config field: ``above`` (the ``#`` lines right above it, without ``# ``) and
    ``inline`` (its trailing comment, or "")."""

    above: list
    inline: str

    @property
    def text(self) -> str:
        return " ".join(self.above + ([self.inline] if self.inline else []))


def field_help(source: Optional[str] = None) -> dict:
    """{(dataclass name, field name): :class:`FieldHelp`} for every annotated field of the classes in
    ``source`` (default: the source of :mod:`adele.config`)."""
    src = inspect.getsource(C) if source is None else source
    lines = src.splitlines()
    inline, full = {}, {}
    for tok in tokenize.generate_tokens(io.StringIO(src).readline):
        if tok.type != tokenize.COMMENT:
            continue
        row, col = tok.start
        text = tok.string.lstrip("#").strip()
        if lines[row - 1][:col].strip():
            inline[row] = text
        else:
            full[row] = text
    out = {}
    for node in ast.parse(src).body:
        if not isinstance(node, ast.ClassDef):
            continue
        for st in node.body:
            if not (isinstance(st, ast.AnnAssign) and isinstance(st.target, ast.Name)):
                continue
            above, row = [], st.lineno - 1
            while row in full:
                above.insert(0, full[row])
                row -= 1
            trailing = " ".join(inline[r] for r in range(st.lineno, (st.end_lineno or st.lineno) + 1) if r in inline)
            out[(node.name, st.target.id)] = FieldHelp(above, trailing)
    return out


def _yaml_value(value) -> str:
    """``value`` as a one-line YAML flow node (lists as ``[a, b]``), as :func:`adele.config.load_yaml` reads it."""
    if isinstance(value, tuple):
        value = list(value)
    return yaml.safe_dump([value], default_flow_style=True, width=10**6).strip()[1:-1]


def show_config(cfg: C.Config, source: str = "") -> str:
    """The resolved ``cfg`` as YAML that :func:`adele.config.load_yaml` reads back, each field with its help
    comment and ``[default: ...]`` where the value differs from the paper default. ``source`` (the config
    file and overrides) goes into the header comment."""
    helps = field_help()
    defaults = C.Config()
    out = [f"# adele config{': ' + source if source else ''}",
           "# each field: value  # help (adele/config.py) [default: paper value, when it differs]"]

    def line(indent: str, key: str, value, default, h: Optional[FieldHelp]) -> None:
        for a in (h.above if h else []):
            out.append(f"{indent}# {a}")
        note = h.inline if h else ""
        if value != default:
            note = (note + " " if note else "") + f"[default: {_yaml_value(default)}]"
        out.append(f"{indent}{key}: {_yaml_value(value)}" + (f"  # {note}" if note else ""))

    line("", "name", cfg.name, defaults.name, helps.get(("Config", "name")))
    for sec in C.SECTIONS:
        obj, dobj = getattr(cfg, sec), getattr(defaults, sec)
        out.append(f"{sec}:")
        for f in dataclasses.fields(obj):
            line("  ", f.name, getattr(obj, f.name), getattr(dobj, f.name), helps.get((type(obj).__name__, f.name)))
    return "\n".join(out) + "\n"


def first_comment(path: str) -> str:
    """The first ``#`` comment line of a YAML file, without the ``# `` ("" when it has none)."""
    with open(path) as f:
        for ln in f:
            s = ln.strip()
            if s.startswith("#"):
                return s.lstrip("#").strip()
    return ""


def list_configs() -> str:
    """One line per packaged config: its name (for ``--config NAME``) and the first line of its comment."""
    cfgs = C.packaged_configs()
    if not cfgs:
        return f"no packaged configs in {C.CONFIG_DIR}\n"
    w = max(len(n) for n in cfgs)
    rows = [f"packaged configs in {C.CONFIG_DIR} (adele-train --config NAME):"]
    rows += [f"  {n:<{w}}  {first_comment(p)}" for n, p in cfgs.items()]
    return "\n".join(rows) + "\n"
