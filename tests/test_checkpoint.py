"""Checkpoints: atomic writes, plain-data-only contents, clear errors, RNG round trips."""

from __future__ import annotations

import random

import numpy as np
import pytest
import torch

from selfsup_depth import __version__
from selfsup_depth.checkpoint import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_FORMAT_VERSION,
    capture_rng_state,
    load_checkpoint,
    restore_rng_state,
    save_checkpoint,
)


class NotPlain:
    pass


def test_save_adds_format_and_version_and_loads_back(tmp_path):
    path = save_checkpoint({"recipe": "demo", "model": {"w": torch.arange(3.0)}, "epoch": 2}, tmp_path / "a" / "c.pt")
    state = load_checkpoint(path, recipe="demo")
    assert state["format"] == CHECKPOINT_FORMAT and state["format_version"] == CHECKPOINT_FORMAT_VERSION
    assert state["library_version"] == __version__ and state["epoch"] == 2
    assert torch.equal(state["model"]["w"], torch.arange(3.0))
    assert sorted(p.name for p in path.parent.iterdir()) == ["c.pt"]  # no temporary file left


def test_failed_write_keeps_the_previous_checkpoint(tmp_path, monkeypatch):
    path = save_checkpoint({"recipe": "demo", "value": 1}, tmp_path / "latest.pt")

    def broken_save(obj, handle):
        handle.write(b"half a checkpoint")
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", broken_save)
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint({"recipe": "demo", "value": 2}, path)
    monkeypatch.undo()
    assert load_checkpoint(path)["value"] == 1
    assert [p.name for p in tmp_path.iterdir()] == ["latest.pt"]


def test_non_plain_entries_are_refused_before_writing(tmp_path):
    with pytest.raises(TypeError, match=r"state\['extra'\]\['obj'\]: NotPlain is not plain data"):
        save_checkpoint({"extra": {"obj": NotPlain()}}, tmp_path / "c.pt")
    with pytest.raises(TypeError, match="keys must be str or int"):
        save_checkpoint({"extra": {(1, 2): 3}}, tmp_path / "c.pt")
    assert list(tmp_path.iterdir()) == []


def test_truncated_and_garbage_files_name_the_path(tmp_path):
    good = save_checkpoint({"recipe": "demo", "model": {"w": torch.zeros(1000)}}, tmp_path / "good.pt")
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(ValueError, match=r"checkpoint '.*truncated\.pt' cannot be read: it is truncated, corrupt"):
        load_checkpoint(truncated)
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint at all")
    with pytest.raises(ValueError, match=r"garbage\.pt' cannot be read"):
        load_checkpoint(garbage)
    with pytest.raises(FileNotFoundError, match=r"missing\.pt' does not exist"):
        load_checkpoint(tmp_path / "missing.pt")


def test_pickled_objects_are_not_loaded(tmp_path):
    path = tmp_path / "pickled.pt"
    torch.save({"format": CHECKPOINT_FORMAT, "format_version": 1, "obj": NotPlain()}, path)
    with pytest.raises(ValueError, match="not a plain-data"):
        load_checkpoint(path)


def test_foreign_newer_and_other_recipe_checkpoints_are_refused(tmp_path):
    foreign = tmp_path / "foreign.pt"
    torch.save({"state_dict": {"w": torch.zeros(1)}}, foreign)
    with pytest.raises(ValueError, match="is not a selfsup_depth checkpoint"):
        load_checkpoint(foreign)
    newer = save_checkpoint({"format_version": CHECKPOINT_FORMAT_VERSION + 1}, tmp_path / "newer.pt")
    with pytest.raises(ValueError, match="has format version 2"):
        load_checkpoint(newer)
    other = save_checkpoint({"recipe": "monodepth2"}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match=r"written by recipe 'monodepth2', not 'mdass'"):
        load_checkpoint(other, recipe="mdass")


def test_rng_states_round_trip_through_a_checkpoint(tmp_path):
    torch.manual_seed(3)
    np.random.seed(3)  # noqa: NPY002
    random.seed(3)
    np.random.standard_normal()  # noqa: NPY002 - leaves a cached Gaussian in the state
    path = save_checkpoint({"rng": capture_rng_state()}, tmp_path / "rng.pt")
    expected = (torch.rand(4), np.random.rand(4), [random.random() for _ in range(4)], np.random.standard_normal())  # noqa: NPY002
    torch.manual_seed(99)
    np.random.seed(99)  # noqa: NPY002
    random.seed(99)
    restore_rng_state(load_checkpoint(path)["rng"])
    got = (torch.rand(4), np.random.rand(4), [random.random() for _ in range(4)], np.random.standard_normal())  # noqa: NPY002
    assert torch.equal(got[0], expected[0])
    np.testing.assert_array_equal(got[1], expected[1])
    assert got[2] == expected[2] and got[3] == expected[3]
