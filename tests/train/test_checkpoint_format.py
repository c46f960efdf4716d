"""Checkpoint format: tensors and plain data only (torch.load(weights_only=True)), bit-exact round trips of
a trainer's state (RNGs, optimiser), legacy files refused unless trusted, crafted pickles always refused,
stale temp files removed."""

import os
import random
import subprocess
import sys

import numpy as np
import pytest
import torch

from tests.e2e.test_bad_inputs import CreatesFile

from adele.train import checkpoint as ckpt
from adele.train import tensorfile


def assert_same_state(a, b, where="state", skip=lambda where, key: False):
    """Two (checkpoint) states equal: types, tensors and numpy arrays bit for bit (dtype, shape, values),
    dict keys in order and a module state_dict's ``_metadata``; ``skip(where, key)`` leaves dict entries
    out (e.g. timings)."""
    assert type(a) is type(b), (where, type(a), type(b))
    if isinstance(a, torch.Tensor):
        assert a.dtype == b.dtype and a.shape == b.shape and torch.equal(a, b), where
    elif isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and np.array_equal(a, b), where
    elif isinstance(a, dict):
        keys = [k for k in a if not skip(where, k)]
        assert keys == [k for k in b if not skip(where, k)], where
        assert getattr(a, "_metadata", None) == getattr(b, "_metadata", None), where
        for k in keys:
            assert_same_state(a[k], b[k], f"{where}[{k!r}]", skip)
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same_state(x, y, f"{where}[{i}]", skip)
    else:
        assert a == b or (a != a and b != b), (where, a, b)


@pytest.fixture(scope="module")
def trainer_state():
    """A real trainer's state after two steps (config, fields, grid, AdamW moments, every RNG)."""
    from tests.train.test_trainer import tiny_cfg

    from adele.data import load_scene
    from adele.train.trainer import Trainer

    cfg = tiny_cfg("train.iterations=4")
    scene = load_scene(cfg.data)
    tr = Trainer(cfg, scene, "cpu")
    tr.step()
    tr.step()
    return tr.state_dict()


def test_trainer_state_round_trips_bit_exactly_through_weights_only(trainer_state, tmp_path):
    st = trainer_state
    assert isinstance(st["views"]["perm"], np.ndarray) and isinstance(st["rng"]["numpy_global"][1], np.ndarray)
    p = ckpt.save_checkpoint(str(tmp_path), 2, st)
    raw = torch.load(p, weights_only=True)  # plain torch, nothing allow-listed
    assert raw["format"] == ckpt.FORMAT and tensorfile.unsafe_globals(p) == []
    back = ckpt.load_checkpoint(p)
    assert_same_state(dict(st, iteration=2, format=ckpt.FORMAT), back)
    # restoring the RNGs from the file continues every stream exactly
    gen = np.random.default_rng(123)
    ckpt.restore_rng(back["rng"], gen, None)
    draws = (random.random(), np.random.rand(), float(torch.rand(())), gen.random())
    ckpt.restore_rng(st["rng"], gen, None)
    assert draws == (random.random(), np.random.rand(), float(torch.rand(())), gen.random())


def test_encode_refuses_objects_it_cannot_store():
    class Thing:
        pass

    with pytest.raises(TypeError, match=r"state\['a'\]\[1\]: .*Thing cannot be stored"):
        tensorfile.encode({"a": [1, Thing()]})
    with pytest.raises(TypeError, match="Python objects"):
        tensorfile.encode(np.array([object()]))
    scalars = tensorfile.decode(tensorfile.encode({"f": np.float32(1.5), "e": np.zeros((0, 3), np.int16)}))
    assert type(scalars["f"]) is np.float32 and scalars["e"].shape == (0, 3) and scalars["e"].dtype == np.int16


def test_legacy_checkpoint_needs_trust_then_is_migrated(trainer_state, tmp_path):
    d = str(tmp_path)
    p = ckpt.checkpoint_path(d, 2)
    torch.save(dict(trainer_state, iteration=2), p)  # how adele wrote checkpoints before the safe format
    assert set(tensorfile.unsafe_globals(p)) <= tensorfile.LEGACY_GLOBALS
    with pytest.raises(ckpt.UnsafeCheckpointError, match="--trust-legacy-checkpoint") as e:
        ckpt.load_checkpoint(p)
    assert e.value.legacy and e.value.path == p
    found = ckpt.find_checkpoint(d, trust_legacy=True)
    assert found.legacy and found.path == p
    assert_same_state(dict(trainer_state, iteration=2), found.state)
    ckpt.migrate_legacy(found)
    assert tensorfile.unsafe_globals(p) == [] and not found.legacy
    assert_same_state(dict(trainer_state, iteration=2, format=ckpt.FORMAT), ckpt.load_checkpoint(p))


def test_crafted_pickle_is_refused_even_when_trusted(tmp_path):
    victim = tmp_path / "pwned"
    p = ckpt.checkpoint_path(str(tmp_path), 3)
    torch.save({"iteration": 3, "x": CreatesFile(str(victim))}, p)
    for trust in (False, True):
        with pytest.raises(ckpt.UnsafeCheckpointError, match="open") as e:
            ckpt.find_checkpoint(str(tmp_path), trust_legacy=trust)
        assert not e.value.legacy
    assert not victim.exists()


def test_truncated_and_foreign_files(tmp_path):
    d = str(tmp_path)
    ckpt.save_checkpoint(d, 1, {"x": torch.ones(2)})
    ckpt.save_checkpoint(d, 2, {"x": torch.zeros(2)})
    p2 = ckpt.checkpoint_path(d, 2)
    data = open(p2, "rb").read()
    open(p2, "wb").write(data[: len(data) // 2])
    with pytest.raises(ckpt.CorruptCheckpointError, match="ckpt_0000002.pt"):
        ckpt.read_checkpoint(p2)
    found = ckpt.find_checkpoint(d)
    assert found.iteration == 1 and [p for p, _ in found.skipped] == [p2]
    with pytest.raises(FileNotFoundError, match="there are: 1, 2"):
        ckpt.find_checkpoint(d, iteration=7)
    torch.save([1, 2], ckpt.checkpoint_path(d, 3))  # a torch file, but not a checkpoint
    with pytest.raises(ckpt.CheckpointError, match="not an adele checkpoint"):
        ckpt.find_checkpoint(d)


def test_stale_temp_files_of_dead_processes_are_removed(tmp_path):
    d = str(tmp_path)
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True).stdout.strip()
    names = [f"ckpt_0000004.pt.tmp-{dead}", f"ckpt_0000004.pt.tmp-{os.getpid()}",
             f"ckpt_0000004.pt.tmp-{os.getppid()}", "notes.tmp-1"]
    for n in names:
        (tmp_path / n).write_bytes(b"partial")
    removed = ckpt.remove_stale_temp_files(d)
    assert [os.path.basename(p) for p in removed] == [names[0]]
    assert sorted(os.listdir(d)) == sorted(names[1:])
