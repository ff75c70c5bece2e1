"""Deployment: :func:`torch.export.export` and ONNX of graphkan models.

Every graphkan layer exports with :func:`torch.export.export`, with dynamic node and edge
counts (``torch.export.Dim``). On the CPU with the fused kernels loaded, the exported
program calls the fused operator ``graphkan::kan_linear_forward`` (the library must be
importable where the program runs: ``import graphkan`` defines it). This module registers
that operator's decomposition into plain torch operations, the library's own torch path
(:func:`graphkan.nn._kan_function.reference_kan_linear`, the reference the kernels are
tested against), in torch's decomposition table, so that

- :func:`torch.onnx.export` (the dynamo exporter) translates graphkan models without
  further ado, the operator written out as ONNX operators, and
- :func:`decompose` turns an exported program into one without graphkan operators, for
  runtimes that do not load graphkan (ExecuTorch, AOTInductor on another machine).

TorchScript (:func:`torch.jit.script`) is refused by every layer; :func:`torch.jit.trace`
by the graph layers, whose traced graph would be fixed: use :func:`torch.export.export`.
See ``docs/deployment.md``.
"""

from __future__ import annotations

import torch
from torch import Tensor

from graphkan import _kernels
from graphkan.nn._kan_function import reference_kan_linear

__all__ = ["decompose"]


def _kan_linear_forward(
    x: Tensor,
    grid: Tensor,
    base_weight: Tensor | None,
    spline_weight: Tensor,
    spline_scaler: Tensor | None,
    bias: Tensor | None,
    options: list[int],
) -> Tensor:
    """``graphkan::kan_linear_forward`` as torch operations: the same options, the torch path."""
    # The operator fuses SiLU's base branch exactly when it is given its weight.
    spec = _kernels.KernelSpec.from_options(options, silu=base_weight is not None)
    return reference_kan_linear(x, grid, base_weight, spline_weight, spline_scaler, bias, spec)


_DECOMPOSITIONS = {torch.ops.graphkan.kan_linear_forward.default: _kan_linear_forward}
# Into torch's table of decompositions, which the ONNX exporter applies to every operator it
# has no translation for. Eager code, torch.export and torch.compile keep the operator (its
# fake kernel gives the shapes; inductor decomposes from a table of its own).
for _operator, _function in _DECOMPOSITIONS.items():
    if _operator not in torch._decomp.decomposition_table:
        torch._decomp.register_decomposition(_operator)(_function)


def decompose(program: torch.export.ExportedProgram) -> torch.export.ExportedProgram:
    """``program`` with graphkan's operators (and torch's non-core ones) decomposed into
    core ATen operators: what runs where graphkan is not installed."""
    table = torch.export.default_decompositions()
    for operator, function in _DECOMPOSITIONS.items():
        table[operator] = function
    return program.run_decompositions(table)
