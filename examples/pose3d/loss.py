"""The paper's training loss: a weighted sum of MSE and MAE over joints (elastic-net style)."""

from __future__ import annotations

from torch import Tensor


def pose_loss(pred: Tensor, target: Tensor, alpha: float = 0.03) -> Tensor:
    r"""``(1-α) · mean_j ||y_j - ŷ_j||₂² + α · mean_j ||y_j - ŷ_j||₁``.

    The mean runs over all joints of the batch (the paper's ``N`` training joints). This
    example trains on targets in **metres**: squared errors in mm would be ~10⁶ times larger
    and swamp the MAE term, which would make α meaningless.

    Args:
        pred: predicted joints.
        target: ground-truth joints, same shape.
        alpha: weight of the MAE term in [0, 1] (default: 0.03).

    Shapes:
        - pred, target: ``(..., J, 3)`` -> scalar
    """
    if pred.shape != target.shape:
        raise ValueError(
            f"pred and target must have the same shape, got {tuple(pred.shape)} "
            f"and {tuple(target.shape)}"
        )
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must be in [0, 1], got {alpha}")
    diff = pred - target
    mse = diff.pow(2).sum(dim=-1).mean()
    mae = diff.abs().sum(dim=-1).mean()
    return (1.0 - alpha) * mse + alpha * mae


__all__ = ["pose_loss"]
