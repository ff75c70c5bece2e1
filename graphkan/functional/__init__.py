"""Stateless functions of graphkan."""

from graphkan.functional.bspline import (
    bspline_basis,
    bspline_basis_derivative,
    check_grid,
    extend_knots,
    make_grid,
)

__all__ = [
    "bspline_basis",
    "bspline_basis_derivative",
    "check_grid",
    "extend_knots",
    "make_grid",
]
