"""Graph Kolmogorov-Arnold layers."""

from graphkan._kernels import release_workspace
from graphkan.nn.graph_kan_conv import GraphKANConv
from graphkan.nn.grn import GRN
from graphkan.nn.kan_linear import KANLinear
from graphkan.nn.spectral_modulation import SpectralModulation

__all__ = ["KANLinear", "SpectralModulation", "GraphKANConv", "GRN", "release_workspace"]
