"""``python -m examples.pose3d prepare``: summaries, converter check, bad arguments."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from examples.pose3d.__main__ import main
from examples.pose3d.datasets.custom import write_custom_file
from examples.pose3d.datasets.embedded import SPLIT

from .test_data_converter import HAVE_BVH, HAVE_PYBULLET


def test_prepare_embedded_summary(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "summary.json"
    assert main(["prepare", "--json", str(out)]) == 0
    summary = json.loads(out.read_text())
    splits = summary["splits"]
    assert [splits[s]["clips"] for s in ("train", "val", "test")] == [len(SPLIT[s]) for s in SPLIT]
    assert splits["train"]["cameras"] == [0, 1, 2, 3]
    assert splits["val"]["frames"] == 4 * 362 and splits["test"]["with_3d"]
    assert set(splits["train"]["clip_names"]).isdisjoint(splits["test"]["clip_names"])
    text = capsys.readouterr().out
    assert "16 joints" in text and "train" in text and "checked in" in text


def test_prepare_custom_and_camera_subset(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    write_custom_file(tmp_path / "mine.npz", np.full((7, 17, 2), 50.0), (100, 100))
    assert main(["prepare", "--dataset", "custom", "--root", str(tmp_path)]) == 0
    assert "7 frames" in capsys.readouterr().out
    out = tmp_path / "s.json"
    assert main(["prepare", "--cameras", "1,3", "--json", str(out)]) == 0
    assert json.loads(out.read_text())["splits"]["val"]["cameras"] == [1, 3]


def test_prepare_refuses_converter_flags_for_other_datasets() -> None:
    assert main(["prepare", "--dataset", "3dhp", "--check-converter"]) == 2


def test_prepare_missing_h36m_files_are_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    assert main(["prepare", "--dataset", "h36m", "--root", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: Human3.6M file") and "VideoPose3D" in err
    assert err.count("\n") == 1
    with pytest.raises(FileNotFoundError, match="VideoPose3D"):  # --debug: the exception
        main(["--debug", "prepare", "--dataset", "h36m", "--root", str(tmp_path)])


@pytest.mark.skipif(not (HAVE_BVH and HAVE_PYBULLET), reason="needs the mocap packages")
def test_prepare_rebuild_and_check(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "mocap.npz"
    assert main(["prepare", "--rebuild", "--root", str(out)]) == 0
    assert main(["prepare", "--check-converter", "--root", str(out)]) == 0
    assert "all 18 clips match" in capsys.readouterr().out
