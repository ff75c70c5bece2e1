"""Tutorial: graphkan layers in a small node classifier on Zachary's karate club.

The code of docs/tutorial.md. It trains a two-layer GraphKANConv model on PyG's
``KarateClub`` graph (34 members, 4 communities, one labelled member per community; the
data ships with PyG, nothing is downloaded) and writes the tutorial's two figures:

- ``docs/_static/tutorial_activation_curves.png``: learned functions phi_{q,p} of the
  output layer, sampled with ``KANLinear.activation_curves``;
- ``docs/_static/tutorial_filter_response.png``: the response of the propagation
  P = (1-s)Â + sÂ² at the Laplacian eigenvalues, from ``SpectralModulation``.

Run from the repository root: ``python docs/tutorial_karate.py`` (a few seconds on a CPU).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, no display

import matplotlib.pyplot as plt
import numpy as np
import torch
from torch import Tensor
from torch_geometric.datasets import KarateClub

from graphkan.nn import GraphKANConv, KANLinear, SpectralModulation

STATIC = Path(__file__).resolve().parent / "_static"


# [model]
class KarateKAN(torch.nn.Module):
    """An embedding, then two GraphKANConv layers: each computes KAN(P h + h).

    Without ``x0`` a layer's residual is its own input h; PoseKAN instead passes the
    network's input to every layer (``conv(h, edge_index, x0=h0)``).
    """

    def __init__(self, in_channels: int, hidden: int, num_classes: int, s: float = 0.2):
        super().__init__()
        self.embed = torch.nn.Linear(in_channels, hidden)
        # tanh keeps the features inside the KAN grids ([-2, 2] here: the layer sees the
        # sum P h + h); outside a grid only the SiLU branch of a KAN layer is active.
        options = dict(s=s, grid_size=5, grid_range=(-2.0, 2.0))
        self.conv1 = GraphKANConv(hidden, hidden, **options)
        self.conv2 = GraphKANConv(hidden, num_classes, **options)

    def forward(self, x: Tensor, edge_index: Tensor) -> Tensor:
        h0 = torch.tanh(self.embed(x))
        h = torch.tanh(self.conv1(h0, edge_index))
        return self.conv2(h, edge_index)  # class logits

    def regularization_loss(self) -> Tensor:
        """The KAN sparsity penalty (L1 + entropy) of both layers."""
        return sum(
            module.regularization_loss()
            for module in self.modules()
            if isinstance(module, KANLinear)
        )


# [/model]


# [train]
def train(epochs: int = 200, seed: int = 0) -> tuple[KarateKAN, float]:
    """Fit on the 4 labelled members; return the model and its accuracy on all 34."""
    torch.manual_seed(seed)
    data = KarateClub()[0]
    model = KarateKAN(data.num_features, hidden=8, num_classes=4)
    optimizer = torch.optim.Adam(model.parameters(), lr=0.01, weight_decay=5e-4)
    for epoch in range(1, epochs + 1):
        model.train()
        optimizer.zero_grad()
        logits = model(data.x, data.edge_index)
        loss = torch.nn.functional.cross_entropy(logits[data.train_mask], data.y[data.train_mask])
        loss = loss + 1e-3 * model.regularization_loss()
        loss.backward()
        optimizer.step()
        if epoch % 50 == 0 or epoch == epochs:
            model.eval()
            with torch.no_grad():
                pred = model(data.x, data.edge_index).argmax(dim=-1)
            accuracy = (pred == data.y).float().mean().item()
            print(f"epoch {epoch:3d}  loss {loss.item():.4f}  accuracy (all nodes) {accuracy:.3f}")
    return model, accuracy


# [/train]


# [curves]
def plot_activation_curves(model: KarateKAN, path: Path, num_inputs: int = 4) -> None:
    """Plot phi_{q,p} of the output layer for its most active inputs p, one row per class q."""
    with torch.no_grad():
        xs, ys = model.conv2.kan.activation_curves(num_points=201)  # (in, P), (out, in, P)
    xs, ys = xs.numpy(), ys.numpy()
    # The inputs whose learned functions vary most (summed over the classes).
    spread = (ys.max(axis=-1) - ys.min(axis=-1)).sum(axis=0)
    inputs = np.argsort(spread)[::-1][:num_inputs]
    num_classes = ys.shape[0]
    fig, axes = plt.subplots(
        num_classes, num_inputs, figsize=(2.3 * num_inputs, 1.8 * num_classes), sharex=True
    )
    for q in range(num_classes):
        for j, p in enumerate(inputs):
            ax = axes[q, j]
            ax.plot(xs[p], ys[q, p], color=f"C{q}")
            ax.axhline(0.0, color="0.8", lw=0.8, zorder=0)
            if q == 0:
                ax.set_title(f"input feature {p}", fontsize=9)
            if j == 0:
                ax.set_ylabel(f"class {q}\n$\\phi_{{{q},p}}(x)$", fontsize=9)
            if q == num_classes - 1:
                ax.set_xlabel("x", fontsize=9)
            ax.tick_params(labelsize=7)
    fig.suptitle("Learned activation functions of the output GraphKANConv", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110, metadata={"Software": None})
    plt.close(fig)


# [/curves]


# [filter]
def normalized_laplacian_eigenvalues(edge_index: Tensor, num_nodes: int) -> np.ndarray:
    """Eigenvalues of L = I - D^-1/2 A D^-1/2, computed densely (an independent check)."""
    adjacency = np.zeros((num_nodes, num_nodes))
    adjacency[edge_index[0].numpy(), edge_index[1].numpy()] = 1.0
    degree = adjacency.sum(axis=1)
    inv_sqrt = np.where(degree > 0, 1.0 / np.sqrt(np.maximum(degree, 1e-12)), 0.0)
    laplacian = np.eye(num_nodes) - inv_sqrt[:, None] * adjacency * inv_sqrt[None, :]
    return np.linalg.eigvalsh(laplacian)


def plot_filter_response(path: Path, values_of_s: tuple[float, ...] = (0.0, 0.2, 0.5, 0.8)):
    """Plot P's response (1 - s·λ)(1 - λ) and the paper's filter h_s(λ) against λ."""
    data = KarateClub()[0]
    eigenvalues = normalized_laplacian_eigenvalues(data.edge_index, data.num_nodes)
    lam = torch.linspace(0.0, 2.0, 401, dtype=torch.float64)
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 3.8))
    for i, s in enumerate(values_of_s):
        module = SpectralModulation(s=s)
        with torch.no_grad():
            response = torch.as_tensor(module.frequency_response(lam)).numpy()
            left.plot(lam.numpy(), response, color=f"C{i}", label=f"s = {s:g}")
            if s > 0:  # h_s is defined for s in (0, 1)
                h = torch.as_tensor(module.filter_response(lam[1:])).numpy()
                right.plot(lam.numpy()[1:], h, color=f"C{i}", label=f"s = {s:g}")
    for ax in (left, right):
        ax.plot(eigenvalues, np.zeros_like(eigenvalues), "|", color="k", ms=12, label=None)
        ax.axhline(0.0, color="0.8", lw=0.8, zorder=0)
        ax.set_xlabel("Laplacian eigenvalue λ")
        ax.legend(fontsize=8)
    left.set_title("propagation P = (1-s)Â + sÂ²: response (1-sλ)(1-λ)", fontsize=10)
    right.set_title("spectral modulation filter h_s(λ) = 1 / ((1+s)λ - sλ²)", fontsize=10)
    right.set_ylim(0.0, 6.0)
    fig.text(0.5, 0.01, "ticks: the eigenvalues of the karate-club graph", ha="center", fontsize=8)
    fig.tight_layout(rect=(0, 0.04, 1, 1))
    fig.savefig(path, dpi=110, metadata={"Software": None})
    plt.close(fig)


# [/filter]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--epochs", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=STATIC, help="folder for the PNGs")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    model, accuracy = train(args.epochs, args.seed)
    plot_activation_curves(model, args.out / "tutorial_activation_curves.png")
    plot_filter_response(args.out / "tutorial_filter_response.png")
    print(f"final accuracy {accuracy:.3f}; figures written to {args.out}")


if __name__ == "__main__":
    main()
