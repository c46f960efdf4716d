"""``adele-train --resume``: choose the checkpoint and check that it fits the config, before anything is written.

:func:`plan_resume` picks the checkpoint -- ``--resume-from N``, else the newest that can be read
(truncated or damaged newer files are reported and skipped; a file that pickles Python objects is
refused, see :mod:`adele.train.checkpoint`) -- and lists what :func:`apply_plan` will do to the
checkpoints directory once everything is validated: delete the temp files of writes that died with their
process, rename checkpoints newer than the chosen one to ``ckpt_*.pt.superseded-<time>`` (so a later
``--resume`` does not continue the abandoned line), and rewrite a trusted legacy checkpoint in the
current format. :func:`check_fits` loads the checkpoint into a CPU trainer built from the new config,
which is exactly what resuming does, so a changed ``model.log2_hashmap_size`` (or any other change of a
tensor's shape or of the optimiser's groups) fails here, naming the config keys that differ from the
checkpoint's.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from typing import Optional

from adele.train import checkpoint as ckpt


class ResumeError(ValueError):
    """The run cannot be resumed as asked (no such checkpoint, unreadable, unsafe, does not fit the config)."""


@dataclass
class ResumePlan:
    """``found``: the chosen checkpoint (None: the run has none yet and starts at iteration 0);
    ``superseded``: newer checkpoint files to rename; ``skipped``: (path, reason) of unreadable newer ones."""

    ckpt_dir: str
    found: Optional[ckpt.Found] = None
    superseded: list = field(default_factory=list)

    @property
    def path(self) -> Optional[str]:
        return self.found.path if self.found else None

    @property
    def skipped(self) -> list:
        return self.found.skipped if self.found else []


def plan_resume(run_dir: str, iteration: Optional[int] = None, trust_legacy: bool = False) -> ResumePlan:
    """Read the checkpoint to resume ``run_dir`` from (module docstring); raises :class:`ResumeError`."""
    d = os.path.join(run_dir, "checkpoints")
    cks = ckpt.list_checkpoints(d)
    if not cks:
        if iteration is not None:
            raise ResumeError(f"--resume-from {iteration}: {d} holds no checkpoints")
        return ResumePlan(d)
    try:
        found = ckpt.find_checkpoint(d, iteration, map_location="cpu", trust_legacy=trust_legacy)
    except (FileNotFoundError, ckpt.CheckpointError) as e:
        raise ResumeError(f"--resume: {e}") from None
    return ResumePlan(d, found, [p for i, p in cks if i > found.iteration])


def _flat(d, prefix: str = "") -> dict:
    out = {}
    for k, v in (d or {}).items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def config_differences(old: Optional[dict], new: dict) -> list:
    """``["key (old -> new)", ...]`` for the config keys whose values differ (nested dicts as to_dict gives)."""
    a, b = _flat(old), _flat(new)
    return [f"{k} ({a.get(k)!r} -> {b.get(k)!r})" for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]


def check_fits(cfg, scene, plan: ResumePlan) -> None:
    """Load the planned checkpoint into a trainer of ``cfg`` on the CPU; :class:`ResumeError` naming the
    checkpoint, the mismatch and the config keys that differ from the checkpoint's when it does not fit."""
    if plan.found is None:
        return
    from adele.config import to_dict
    from adele.train.trainer import Trainer

    st = plan.found.state
    try:
        Trainer(cfg, scene, "cpu", build_grid=False).load_state_dict(st)
    except (RuntimeError, KeyError, ValueError, IndexError, TypeError) as e:
        first = (str(e).strip().splitlines() or [type(e).__name__])[0]
        diff = config_differences(st.get("config") if isinstance(st, dict) else None, to_dict(cfg))
        hint = ("; config keys that differ from the checkpoint's: " + ", ".join(diff[:8])
                + (f" and {len(diff) - 8} more" if len(diff) > 8 else "")) if diff else ""
        raise ResumeError(f"--resume: checkpoint {plan.path} does not fit the config ({first}){hint}") from None


def apply_plan(plan: ResumePlan) -> list:
    """Carry out the planned changes to the checkpoints directory (after validation, before training);
    returns one line per change for the console."""
    notes = [f"removed {p} (temp file of a write that did not finish)" for p in ckpt.remove_stale_temp_files(plan.ckpt_dir)]
    stamp = time.strftime("%Y%m%d-%H%M%S")
    for p in plan.superseded:
        os.replace(p, f"{p}.superseded-{stamp}")
        notes.append(f"renamed {os.path.basename(p)} to {os.path.basename(p)}.superseded-{stamp} "
                     f"(newer than checkpoint {plan.found.iteration})")
    if plan.found is not None and plan.found.legacy:
        ckpt.migrate_legacy(plan.found)
        notes.append(f"rewrote {plan.path} in the safe checkpoint format ({ckpt.FORMAT})")
    if plan.found is not None:
        plan.found.state = None  # training loads it again, on its device
    return notes
