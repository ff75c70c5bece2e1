"""The lifter's commands end to end: train -> evaluate -> infer -> visualize, and --help."""

from __future__ import annotations

import json
from dataclasses import fields

import numpy as np
import pytest

from examples.pose3d.__main__ import main
from examples.pose3d.checkpoint import CheckpointError
from examples.pose3d.config import PRESETS, Config, resolve_config

TINY = [
    "--hidden",
    "8",
    "--num-blocks",
    "1",
    "--layers-per-block",
    "1",
    "--grid-size",
    "3",
    "--max-train-frames",
    "400",
    "--max-val-frames",
    "100",
    "--threads",
    "1",
    "--no-progress",
]


@pytest.mark.parametrize("command", ["train", "evaluate", "infer", "visualize"])
def test_help(command, capsys):
    with pytest.raises(SystemExit) as exc:
        main([command, "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "usage:" in out
    if command == "train":
        for f in fields(Config):
            if f.name != "preset":
                assert "--" + f.name.replace("_", "-") in out, f.name
        assert "--resume" in out and "--config" in out and "--preset" in out


def test_presets_and_config_files(tmp_path):
    assert resolve_config("paper").hidden == 240 and resolve_config("paper").epochs == 30
    quick = resolve_config("quick")
    assert quick.hidden == PRESETS["quick"]["hidden"] and quick.preset == "quick"
    (tmp_path / "c.json").write_text(json.dumps({"hidden": 32, "seed": 3}))
    (tmp_path / "c.toml").write_text('variant = "official"\nlr = 0.01\n')
    cfg = resolve_config("quick", tmp_path / "c.json", {"seed": 5})
    assert (cfg.hidden, cfg.seed) == (32, 5)  # file over preset, command line over file
    cfg = resolve_config("paper", tmp_path / "c.toml")
    assert (cfg.variant, cfg.lr) == ("official", 0.01)
    (tmp_path / "bad.json").write_text(json.dumps({"hiden": 32}))
    with pytest.raises(ValueError, match="unknown config keys.*hiden"):
        resolve_config("paper", tmp_path / "bad.json")
    with pytest.raises(ValueError, match="variant"):
        resolve_config("paper", overrides={"variant": "gcn"})
    with pytest.raises(ValueError, match="val_split must differ"):
        resolve_config("paper", overrides={"val_split": "test"})


def test_print_config(capsys):
    assert main(["train", "--preset", "quick", "--seed", "4", "--print-config"]) == 0
    cfg = json.loads(capsys.readouterr().out)
    assert cfg["seed"] == 4 and cfg["preset"] == "quick"


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs")
    assert (
        main(
            [
                "train",
                "--preset",
                "quick",
                *TINY,
                "--epochs",
                "1",
                "--out-dir",
                str(out),
                "--run-name",
                "tiny",
            ]
        )
        == 0
    )
    return out / "tiny"


def test_evaluate_embedded_per_action_and_clip(run_dir, capsys):
    assert main(["evaluate", "--checkpoint", str(run_dir)]) == 0
    out = capsys.readouterr().out
    assert "#1 MPJPE" in out and "#2 PA-MPJPE" in out
    res = json.loads((run_dir / "eval-embedded-test" / "metrics.json").read_text())
    assert (run_dir / "eval-embedded-test" / "metrics.md").is_file()
    assert res["split"] == "test" and res["num_frames"] > 1000
    assert set(res["per_action"]) >= {"walk", "kick"}
    assert any(k.startswith("cmu_01_01/") for k in res["per_clip"])
    assert np.isclose(res["mpjpe"], np.mean([v["mpjpe"] for v in res["per_action"].values()]))
    assert 0 < res["pa_mpjpe"] < res["mpjpe"]
    assert 0 <= res["pck"] <= 100 and 0 <= res["auc"] <= 100


def test_evaluate_custom_dataset(run_dir, tmp_path):
    from examples.pose3d.datasets import load_sequences
    from examples.pose3d.datasets.custom import write_custom_file

    seq = load_sequences("embedded", "test")[0]
    w, h = seq.image_size
    px = (seq.keypoints_2d[:50] + np.array([1.0, h / w])) * w / 2.0
    write_custom_file(tmp_path / "mine.npz", px, (w, h), poses_3d=seq.poses_3d[:50], action="mine")
    assert (
        main(
            [
                "evaluate",
                "--checkpoint",
                str(run_dir),
                "--dataset",
                "custom",
                "--root",
                str(tmp_path / "mine.npz"),
                "--out",
                str(tmp_path / "ev"),
            ]
        )
        == 0
    )
    res = json.loads((tmp_path / "ev" / "metrics.json").read_text())
    assert res["num_frames"] == 50 and list(res["per_action"]) == ["mine"]


def test_infer_coco_and_h36m_inputs(run_dir, tmp_path, capsys):
    rng = np.random.default_rng(0)
    coco = rng.uniform(300, 700, (3, 17, 2)).astype(np.float32)
    np.savez(tmp_path / "coco.npz", keypoints=coco, image_size=np.array([1000, 1000]))
    out = tmp_path / "inf"
    assert (
        main(
            [
                "infer",
                "--checkpoint",
                str(run_dir),
                "--input",
                str(tmp_path / "coco.npz"),
                "--layout",
                "coco17",
                "--frames",
                "0",
                "2",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    with np.load(out / "poses_3d.npz") as data:
        assert data["poses_3d"].shape == (3, 16, 3)
    assert json.loads((out / "poses_3d.json").read_text())["joint_names"][0] == "Hip"
    assert (out / "frame-00000.png").is_file() and (out / "frame-00002.png").is_file()
    (tmp_path / "h36m.json").write_text(json.dumps({"keypoints": coco[0, :16].tolist()}))
    assert (
        main(
            [
                "infer",
                "--checkpoint",
                str(run_dir),
                "--input",
                str(tmp_path / "h36m.json"),
                "--image-size",
                "1000",
                "1000",
                "--frames",
                "--out",
                str(out),
            ]
        )
        == 0
    )


def test_infer_wrong_joint_count_is_a_clear_error(run_dir, tmp_path, capsys):
    np.savez(tmp_path / "k.npz", keypoints=np.zeros((2, 15, 2)), image_size=np.array([10, 10]))
    out = ["--out", str(tmp_path / "o")]
    with pytest.raises(ValueError, match="15-joint"):
        main(
            [
                "--debug",
                "infer",
                "--checkpoint",
                str(run_dir),
                "--input",
                str(tmp_path / "k.npz"),
                *out,
            ]
        )
    np.savez(tmp_path / "n.npz", keypoints=np.zeros((2, 16, 2)))
    assert (
        main(["infer", "--checkpoint", str(run_dir), "--input", str(tmp_path / "n.npz"), *out]) == 2
    )
    assert "error: the image size is unknown" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_visualize_all(run_dir, capsys):
    assert main(["visualize", "--checkpoint", str(run_dir), "--num-samples", "2"]) == 0
    figures = run_dir / "figures"
    names = {p.name for p in figures.iterdir()}
    assert {
        "samples-embedded-test.png",
        "training-curves.png",
        "filter-s0.2.png",
        "activations-blocks_0_layers_0_kan.png",
    } <= names
    assert main(["visualize", "--checkpoint", str(run_dir), "--list-layers"]) == 0
    assert "end.kan" in capsys.readouterr().out
    capsys.readouterr()
    args = ["visualize", "--checkpoint", str(run_dir), "--what", "activations", "--layer", "nope"]
    assert main(args) == 2
    assert capsys.readouterr().err.startswith("error: unknown layer 'nope'")


def test_corrupted_checkpoint_through_the_cli(run_dir, tmp_path, capsys):
    broken = tmp_path / "broken.pt"
    broken.write_bytes((run_dir / "best.pt").read_bytes()[:1000])
    assert main(["evaluate", "--checkpoint", str(broken)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: checkpoint {broken} is corrupted or truncated")
    assert err.count("\n") == 1 and "Traceback" not in err
    with pytest.raises(CheckpointError, match="corrupted or truncated"):
        main(["--debug", "evaluate", "--checkpoint", str(broken)])
