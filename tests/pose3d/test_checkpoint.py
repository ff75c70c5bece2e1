"""Checkpoints: atomic writes, exact round trips, clear errors for bad files and configs."""

from __future__ import annotations

import os
import random

import numpy as np
import pytest
import torch

from examples.pose3d import checkpoint as ckpt
from examples.pose3d.checkpoint import (
    CheckpointError,
    check_config_match,
    load_checkpoint,
    load_model_weights,
    save_checkpoint,
)


def _save(path, model=None, **kw):
    model = model or torch.nn.Linear(3, 2)
    return save_checkpoint(
        path, model=model, config={"hidden": 8, "variant": "paper"}, epoch=kw.pop("epoch", 1), **kw
    )


def test_round_trip_restores_everything(tmp_path):
    torch.manual_seed(0)
    model = torch.nn.Linear(3, 2)
    opt = torch.optim.Adam(model.parameters(), amsgrad=True)
    model(torch.randn(4, 3)).sum().backward()
    opt.step()
    sched = torch.optim.lr_scheduler.StepLR(opt, 2, 0.5)
    gen = torch.Generator().manual_seed(5)
    gen_state = gen.get_state()
    random.seed(1)
    np.random.seed(2)
    save_checkpoint(
        tmp_path / "c.pt",
        model=model,
        config={"a": 1},
        epoch=3,
        optimizer=opt,
        scheduler=sched,
        generator=gen,
        extra={"best_val": 1.5},
    )
    expected = (torch.rand(3), np.random.rand(3), random.random())
    torch.manual_seed(99)
    np.random.seed(99)
    random.seed(99)
    state = load_checkpoint(tmp_path / "c.pt", expected_model_config={"a": 1})
    ckpt.set_rng_state(state["rng"])
    assert torch.equal(torch.rand(3), expected[0])
    np.testing.assert_array_equal(np.random.rand(3), expected[1])
    assert random.random() == expected[2]
    assert state["epoch"] == 3 and state["extra"]["best_val"] == 1.5
    assert torch.equal(state["generator"], gen_state)
    fresh = torch.nn.Linear(3, 2)
    load_model_weights(fresh, state)
    assert torch.equal(fresh.weight, model.weight)
    opt2 = torch.optim.Adam(fresh.parameters(), amsgrad=True)
    opt2.load_state_dict(state["optimizer"])
    assert torch.equal(
        opt2.state_dict()["state"][0]["max_exp_avg_sq"],
        opt.state_dict()["state"][0]["max_exp_avg_sq"],
    )


def test_truncated_file_is_a_clear_error(tmp_path):
    path = _save(tmp_path / "c.pt")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="corrupted or truncated"):
        load_checkpoint(path)
    path.write_bytes(b"")
    with pytest.raises(CheckpointError, match="empty"):
        load_checkpoint(path)


def test_garbage_and_foreign_files_are_clear_errors(tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(os.urandom(4096))
    with pytest.raises(CheckpointError, match="corrupted or truncated"):
        load_checkpoint(bad)
    torch.save({"weights": torch.zeros(2)}, tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match="not a PoseKAN checkpoint"):
        load_checkpoint(tmp_path / "foreign.pt")
    with pytest.raises(FileNotFoundError):
        load_checkpoint(tmp_path / "missing.pt")


class _Evil:
    def __reduce__(self):
        return (os.system, ("echo pwned",))


def test_pickled_code_is_refused(tmp_path):
    torch.save(
        {"format_version": 1, "epoch": 1, "config": {}, "model": {}, "x": _Evil()},
        tmp_path / "evil.pt",
    )
    with pytest.raises(CheckpointError, match=r"refused.*posix\.system.*nothing of it") as e:
        load_checkpoint(tmp_path / "evil.pt")
    assert "weights_only" not in str(e.value) and "corrupted" not in str(e.value)


def test_crash_during_save_keeps_the_previous_checkpoint(tmp_path, monkeypatch):
    path = _save(tmp_path / "last.pt", epoch=1)
    before = path.read_bytes()

    def crash(*args, **kwargs):
        raise OSError("simulated power cut")

    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(OSError, match="power cut"):
        _save(tmp_path / "last.pt", epoch=2)
    assert path.read_bytes() == before
    assert load_checkpoint(path)["epoch"] == 1
    assert [p.name for p in tmp_path.iterdir()] == ["last.pt"]  # no temp file left


def test_config_mismatch_names_the_keys(tmp_path):
    path = _save(tmp_path / "c.pt")
    with pytest.raises(CheckpointError, match=r"hidden: checkpoint has 8, expected 240"):
        load_checkpoint(path, expected_model_config={"hidden": 240, "variant": "paper"})
    with pytest.raises(CheckpointError, match="variant"):
        check_config_match({"variant": "paper"}, {"variant": "official"})


def test_weights_for_another_model_are_a_clear_error(tmp_path):
    state = load_checkpoint(_save(tmp_path / "c.pt"))
    with pytest.raises(CheckpointError, match="does not fit this model"):
        load_model_weights(torch.nn.Linear(4, 2), state)
