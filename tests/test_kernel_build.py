"""First use of the fused kernels: a notice while they compile, and an explicit prebuild."""

import os
import subprocess
import sys

import pytest

from graphkan import _kernels


@pytest.fixture
def fresh_loader(monkeypatch):
    """_kernels as before its first load, with torch's compiler replaced by a stub."""
    monkeypatch.setattr(_kernels, "_module", None)
    monkeypatch.setattr(_kernels, "_failed", None)
    monkeypatch.delenv("GRAPHKAN_DISABLE_KERNELS", raising=False)
    calls = []

    def fake_load(**kwargs):
        calls.append(kwargs["name"])
        return object()

    monkeypatch.setattr("torch.utils.cpp_extension.load", fake_load)
    return calls


@pytest.mark.parametrize("current", [False, True])
def test_a_build_is_announced_on_stderr_and_only_then(fresh_loader, monkeypatch, capsys, current):
    monkeypatch.setattr(_kernels, "_build_is_current", lambda: current)
    assert _kernels._load() is not None and fresh_loader == [_kernels._NAME]
    err = capsys.readouterr().err
    if current:
        assert err == ""
    else:
        assert "compiling the fused CPU kernels" in err and "kernels ready in" in err


def test_build_is_current_sees_the_compiled_library():
    if not _kernels.available():
        pytest.skip(f"fused kernels unavailable: {_kernels.unavailable_reason()}")
    assert _kernels._build_is_current()


def _cli(*args, **env):
    return subprocess.run(
        [sys.executable, "-m", "graphkan.kernels", *args],
        capture_output=True,
        text=True,
        env={**os.environ, **env},
        timeout=300,
    )


def test_prebuild_cli_reports_why_kernels_are_unavailable():
    build = _cli("build", GRAPHKAN_DISABLE_KERNELS="1")
    assert build.returncode == 1
    assert "disabled by GRAPHKAN_DISABLE_KERNELS" in build.stderr
    status = _cli("status", GRAPHKAN_DISABLE_KERNELS="1")
    assert status.returncode == 0 and "unavailable" in status.stderr


def test_prebuild_cli_builds():
    if not _kernels.available():
        pytest.skip(f"fused kernels unavailable: {_kernels.unavailable_reason()}")
    result = _cli("build")
    assert result.returncode == 0 and "available" in result.stdout
