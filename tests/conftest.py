"""Shared test helpers."""

import pytest

from graphkan import _kernels
from graphkan.nn import _kan_function

KAN_BACKENDS = ["kernels", "torch"]


def use_kan_backend(name: str, monkeypatch: pytest.MonkeyPatch) -> str:
    """Run KANLinear on the fused C++ kernels or on the plain torch implementation (the
    kernels' test is skipped where they cannot be built)."""
    if name == "torch":
        monkeypatch.setattr(_kan_function, "_use_kernels", lambda x, order: False)
    elif not _kernels.available():
        pytest.skip(f"fused kernels unavailable: {_kernels.unavailable_reason()}")
    return name
