"""The restricted unpickler refuses crafted files and never runs their code."""

from __future__ import annotations

import collections
import os
import pickle
from pathlib import Path

import numpy as np
import pytest

from examples.pose3d.datasets import load_sequences
from examples.pose3d.datasets.safe_npz import UnsafePickleError, load_npz, safe_loads


class _WritesFile:
    """Unpickling this calls ``open(path, "w")``: creates a file as a visible side effect."""

    def __init__(self, path: str) -> None:
        self.path = path

    def __reduce__(self) -> tuple:
        return (open, (self.path, "w"))


class _RunsShell:
    """Unpickling this calls ``os.system(command)``."""

    def __init__(self, command: str) -> None:
        self.command = command

    def __reduce__(self) -> tuple:
        return (os.system, (self.command,))


def _malicious_3d(path: Path, payload: object) -> None:
    data = {"S1": {"Walking": np.zeros((2, 32, 3), np.float32), "x": payload}}
    np.savez(path, positions_3d=data)


def test_plain_containers_and_arrays_round_trip(tmp_path: Path) -> None:
    data = {"S1": {"Walking 1": np.arange(6, dtype=np.float32).reshape(1, 2, 3)},
            "meta": [1, 2.5, "a", None, (True, np.int64(3))]}  # fmt: skip
    np.savez_compressed(tmp_path / "ok.npz", positions_3d=data, plain=np.ones(3))
    out = load_npz(tmp_path / "ok.npz")
    np.testing.assert_array_equal(out["positions_3d"]["S1"]["Walking 1"], data["S1"]["Walking 1"])
    assert out["positions_3d"]["meta"] == data["meta"]
    np.testing.assert_array_equal(out["plain"], np.ones(3))


def test_reduce_to_open_is_refused_and_nothing_runs(tmp_path: Path) -> None:
    marker = tmp_path / "pwned.txt"
    path = tmp_path / "evil.npz"
    _malicious_3d(path, _WritesFile(str(marker)))
    # The payload is live: a plain allow_pickle load executes it.
    with np.load(path, allow_pickle=True) as f:
        f["positions_3d"]
    assert marker.exists()
    marker.unlink()
    with pytest.raises(UnsafePickleError, match=r"io\.open|builtins\.open"):
        load_npz(path)
    assert not marker.exists()


def test_os_system_payload_is_refused(tmp_path: Path) -> None:
    marker = tmp_path / "shell-ran"
    path = tmp_path / "evil.npz"
    _malicious_3d(path, _RunsShell(f"touch {marker}"))
    with pytest.raises(UnsafePickleError, match="system"):
        load_npz(path)
    assert not marker.exists()


def test_loader_refuses_a_malicious_h36m_file(tmp_path: Path) -> None:
    marker = tmp_path / "pwned.txt"
    _malicious_3d(tmp_path / "data_3d_h36m.npz", _WritesFile(str(marker)))
    meta = {"num_joints": 17, "keypoints_symmetry": [[4, 5, 6, 11, 12, 13], [1, 2, 3, 14, 15, 16]]}
    p2d = {"S9": {"Walking": [np.zeros((2, 17, 2), np.float32)] * 4}}
    np.savez(tmp_path / "data_2d_h36m_gt.npz", positions_2d=p2d, metadata=meta)
    with pytest.raises(UnsafePickleError, match="refusing to unpickle"):
        load_sequences("h36m", "test", root=str(tmp_path))
    assert not marker.exists()


@pytest.mark.parametrize(
    "payload",
    [
        collections.OrderedDict(a=1),  # a harmless but disallowed class
        {1, 2, 3},  # builtins.set is not in the allowed list either
        slice(1, 2),  # builtins.slice
    ],
)
def test_other_globals_are_refused(payload: object) -> None:
    with pytest.raises(UnsafePickleError, match="refusing"):
        safe_loads(pickle.dumps({"a": payload}, protocol=3))


def test_eval_via_stack_global_and_corrupt_streams() -> None:
    # Hand-written protocol-4 pickle: STACK_GLOBAL builtins.eval, then REDUCE.
    evil = (
        b"\x80\x04\x8c\x08builtins\x94\x8c\x04eval\x94\x93\x94"
        b"\x8c\x1a__import__('os').getpid()\x94\x85\x94R\x94."
    )
    with pytest.raises(UnsafePickleError, match="builtins.eval"):
        safe_loads(evil)
    with pytest.raises(UnsafePickleError, match="unreadable"):
        safe_loads(b"\x80\x04not a pickle")


def test_not_an_npz(tmp_path: Path) -> None:
    (tmp_path / "x.npz").write_text("hello")
    with pytest.raises(ValueError, match="not an .npz"):
        load_npz(tmp_path / "x.npz")
    np.savez(tmp_path / "y.npz", a=np.zeros(2))
    with pytest.raises(KeyError, match="no array 'b'"):
        load_npz(tmp_path / "y.npz", ["b"])


@pytest.mark.parametrize("protocol", [2, 3, 4, 5])
def test_every_pickle_protocol_of_plain_data_loads(protocol: int) -> None:
    data = {"S1": {"Walking": np.arange(12, dtype=np.float32).reshape(2, 2, 3)}, "n": [1, "x"]}
    out = safe_loads(pickle.dumps(data, protocol=protocol))
    np.testing.assert_array_equal(out["S1"]["Walking"], data["S1"]["Walking"])
    assert out["n"] == [1, "x"]
