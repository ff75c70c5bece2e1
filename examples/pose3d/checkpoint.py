"""Crash-safe checkpoints.

Saving writes a temporary file next to the target, flushes and fsyncs it, then
``os.replace``-s it over the target (atomic on POSIX) and fsyncs the folder: a crash at
any moment leaves either the old or the new checkpoint, never a torn one. Loading uses
``torch.load(weights_only=True)``, so a checkpoint cannot execute code; a truncated or
corrupted file and a model-config mismatch raise :class:`CheckpointError` with the reason.
"""

from __future__ import annotations

import io
import os
import random
from pathlib import Path
from typing import Any

import numpy as np
import torch

FORMAT_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint that cannot be used: unreadable, corrupted, or for another model."""


def atomic_save(obj: Any, path: str | Path) -> Path:
    """``torch.save`` ``obj`` to ``path`` atomically (temp file + fsync + ``os.replace``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    try:
        with open(tmp, "wb") as fh:
            fh.write(buffer.getbuffer())
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)
    return path


def rng_state() -> dict[str, Any]:
    """Global RNG states in a ``weights_only``-loadable form (tensors and plain types)."""
    np_state = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "numpy": {
            "keys": torch.from_numpy(np_state[1].astype(np.int64)),
            "pos": int(np_state[2]),
            "has_gauss": int(np_state[3]),
            "cached_gaussian": float(np_state[4]),
        },
        "python": _python_state_to_plain(random.getstate()),
    }


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore the states captured by :func:`rng_state`."""
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state(
        (
            "MT19937",
            n["keys"].numpy().astype(np.uint32),
            n["pos"],
            n["has_gauss"],
            n["cached_gaussian"],
        )
    )
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))


def _python_state_to_plain(state: tuple) -> list:
    version, internal, gauss = state
    return [version, list(internal), gauss]


def save_checkpoint(
    path: str | Path,
    *,
    model: torch.nn.Module,
    config: dict[str, Any],
    epoch: int,
    optimizer: torch.optim.Optimizer | None = None,
    scheduler: Any = None,
    generator: torch.Generator | None = None,
    extra: dict[str, Any] | None = None,
) -> Path:
    """Save everything needed to resume exactly after ``epoch`` (1-based, completed)."""
    state = {
        "format_version": FORMAT_VERSION,
        "epoch": int(epoch),
        "config": dict(config),
        "model": model.state_dict(),
        "optimizer": optimizer.state_dict() if optimizer is not None else None,
        "scheduler": scheduler.state_dict() if scheduler is not None else None,
        "generator": generator.get_state() if generator is not None else None,
        "rng": rng_state(),
        "extra": dict(extra or {}),
    }
    return atomic_save(state, path)


def load_checkpoint(
    path: str | Path, expected_model_config: dict[str, Any] | None = None
) -> dict[str, Any]:
    """Load and check a checkpoint written by :func:`save_checkpoint`.

    Args:
        path: the checkpoint file.
        expected_model_config: if given, every key must equal the checkpoint's config value.

    Raises:
        FileNotFoundError: no such file.
        CheckpointError: truncated/corrupted file, foreign content, or a config mismatch.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    if path.stat().st_size == 0:
        raise CheckpointError(f"checkpoint {path} is empty (0 bytes): the file is truncated")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for torn/garbage files
        raise CheckpointError(
            f"checkpoint {path} is corrupted or truncated and cannot be read "
            f"({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''})"
        ) from exc
    required = ("format_version", "epoch", "config", "model")
    if not isinstance(state, dict) or any(k not in state for k in required):
        raise CheckpointError(f"{path} is not a PoseKAN checkpoint: expected keys {required}")
    if state["format_version"] != FORMAT_VERSION:
        raise CheckpointError(
            f"{path} has checkpoint format {state['format_version']}, "
            f"this code reads format {FORMAT_VERSION}"
        )
    if expected_model_config is not None:
        check_config_match(state["config"], expected_model_config, source=str(path))
    return state


def check_config_match(saved: dict[str, Any], expected: dict[str, Any], source: str = "") -> None:
    """Raise CheckpointError listing every key whose saved value differs from the expected."""
    diffs = [
        f"{k}: checkpoint has {saved.get(k)!r}, expected {v!r}"
        for k, v in expected.items()
        if saved.get(k) != v
    ]
    if diffs:
        raise CheckpointError(
            f"checkpoint {source} does not match the model config: " + "; ".join(diffs)
        )


def load_model_weights(model: torch.nn.Module, state: dict[str, Any], source: str = "") -> None:
    """``load_state_dict`` with a CheckpointError naming missing/unexpected/mis-shaped keys."""
    try:
        model.load_state_dict(state["model"], strict=True)
    except RuntimeError as exc:
        raise CheckpointError(f"checkpoint {source} does not fit this model: {exc}") from exc
