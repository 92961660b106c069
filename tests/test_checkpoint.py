"""Checkpoint files: atomic writes, weights_only loading, clear refusal of corrupted or foreign files."""

from __future__ import annotations

import argparse
import random

import pytest
import torch

from navrl.experiment.checkpoint import CheckpointError, load_checkpoint, rng_state, save_checkpoint, set_rng_state


def test_round_trip_and_kind(tmp_path):
    path = save_checkpoint(tmp_path / "c.pt", {"w": torch.arange(4.0), "step": 7, "name": "x"}, kind="training")
    obj = load_checkpoint(path, kind="training")
    assert obj["step"] == 7 and obj["name"] == "x"
    torch.testing.assert_close(obj["w"], torch.arange(4.0))
    with pytest.raises(CheckpointError, match="'training' checkpoint, expected policy"):
        load_checkpoint(path, kind="policy")
    assert not list(tmp_path.glob(".*.tmp"))  # the temp file was renamed away


def test_corrupted_and_foreign_files_are_refused(tmp_path):
    path = save_checkpoint(tmp_path / "c.pt", {"w": torch.randn(1000)}, kind="training")
    data = path.read_bytes()
    (tmp_path / "truncated.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="corrupted or foreign"):
        load_checkpoint(tmp_path / "truncated.pt")
    (tmp_path / "noise.pt").write_bytes(bytes(range(256)) * 10)
    with pytest.raises(CheckpointError, match="corrupted or foreign"):
        load_checkpoint(tmp_path / "noise.pt")
    torch.save({"state_dict": {"w": torch.zeros(2)}}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="not a navrl checkpoint"):
        load_checkpoint(tmp_path / "other.pt")
    # a pickle holding an arbitrary object is refused by weights_only loading
    torch.save({"format": "navrl-checkpoint", "obj": argparse.Namespace(a=1)}, tmp_path / "pickle.pt")
    with pytest.raises(CheckpointError):
        load_checkpoint(tmp_path / "pickle.pt")
    with pytest.raises(FileNotFoundError):
        load_checkpoint(tmp_path / "missing.pt")


def test_rng_state_round_trip(tmp_path):
    state = rng_state()
    a = (torch.rand(3), random.random())
    save_checkpoint(tmp_path / "r.pt", {"rng": state}, kind="rng")
    set_rng_state(load_checkpoint(tmp_path / "r.pt")["rng"])
    b = (torch.rand(3), random.random())
    torch.testing.assert_close(a[0], b[0])
    assert a[1] == b[1]
