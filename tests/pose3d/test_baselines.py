"""Baselines of issue 11: the registry, shapes, counts, the equal-parameter width, the
checkpoint shape check, FLOPs, and grid updates with the optimiser's state."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch
from torch import nn

from examples.pose3d.baselines import PoseGCNLayer, SemGraphConv
from examples.pose3d.baselines._common import dense_adjacency
from examples.pose3d.checkpoint import check_model_state
from examples.pose3d.config import Config, resolve_config
from examples.pose3d.grids import grid_update_due, out_of_grid_fraction, update_kan_grids
from examples.pose3d.model import MODELS, build_model, count_parameters, width_for_params
from examples.pose3d.skeleton import get_skeleton
from examples.pose3d.study import flops_per_sample
from graphkan.nn import KANLinear

EDGES = get_skeleton(16).edge_index()
SMALL = {"hidden": 6, "num_blocks": 1, "layers_per_block": 2, "grid_size": 3}


def _config(model: str, **kw) -> Config:
    return resolve_config("quick", overrides={"model": model, **SMALL, **kw})


@pytest.mark.parametrize("name", sorted(MODELS))
@pytest.mark.parametrize("center", [False, True])
def test_every_model_lifts_and_loads(name, center):
    config = _config(name, center_input=center)
    torch.manual_seed(0)
    model = build_model(config, EDGES)
    x = torch.randn(5, 16, 2)
    y = model(x)
    assert y.shape == (5, 16, 3) and torch.isfinite(y).all()
    assert model.num_joints == 16
    assert count_parameters(model) > 0
    y.square().mean().backward()
    assert all(p.grad is not None for p in model.parameters())
    # The checkpoint's shape check (before building) agrees with the built model.
    bigger = replace(config, hidden=9, num_blocks=3, layers_per_block=3)
    check_model_state(bigger, build_model(bigger, EDGES).state_dict(), "test")
    model.eval()
    if center and name != "mean_pose":  # a shift of the whole 2D pose changes nothing
        assert torch.allclose(model(x), model(x + torch.tensor([0.3, -0.2])), atol=1e-5)


def test_posekan_official_alias():
    c = resolve_config("quick", overrides={"model": "posekan_official"})
    assert (c.model, c.variant, c.learnable_modulation) == ("posekan", "official", False)


def test_posegcn_is_posekan_without_splines():
    kan = build_model(_config("posekan"), EDGES)
    gcn = build_model(_config("posegcn"), EDGES)
    assert not any(isinstance(m, KANLinear) for m in gcn.modules())

    # Same network, a layer of the same name in every place a PoseKAN layer is.
    kan_layers = {n for n, m in kan.named_modules() if hasattr(m, "kan")}
    gcn_layers = {n for n, m in gcn.named_modules() if isinstance(m, PoseGCNLayer)}
    # start + (2 layers + closing) per block + end
    assert kan_layers == gcn_layers and len(kan_layers) == 1 + 1 * (2 + 1) + 1
    assert type(kan) is type(gcn)


def test_posegcn_layer_is_linear_after_silu():
    layer = PoseGCNLayer(4, 3, s=0.2)
    x = torch.randn(2, 16, 4)
    p = layer.propagation(x, EDGES)
    expected = nn.functional.linear(
        nn.functional.silu(p + x), layer.linear.weight, layer.linear.bias
    )
    assert torch.allclose(layer(x, EDGES), expected, atol=1e-6)


def test_semantic_adjacency_rows_are_neighbourhood_softmax():
    adj = dense_adjacency(EDGES, 16)
    conv = SemGraphConv(3, 4, adj)
    with torch.no_grad():
        conv.m.uniform_(-2, 2)
    a = conv.semantic_adjacency()
    assert torch.allclose(a.sum(dim=1), torch.ones(16))
    assert (a[(adj + torch.eye(16)) == 0] == 0).all()


@pytest.mark.parametrize("name", ["posegcn", "martinez", "semgcn"])
def test_width_for_params_is_the_closest(name):
    target = count_parameters(build_model(_config("posekan"), EDGES))
    config = _config(name)
    w = width_for_params(config, EDGES, target)

    def gap(h):
        return abs(count_parameters(build_model(replace(config, hidden=h), EDGES)) - target)

    assert gap(w) <= gap(w - 1) and gap(w) <= gap(w + 1)


def test_flops_per_sample_counts_the_products():
    class Tiny(nn.Module):
        def __init__(self):
            super().__init__()
            self.lin = nn.Linear(2, 5)

        def forward(self, x):
            return self.lin(x)

    assert flops_per_sample(Tiny(), num_joints=7) == 2 * 7 * 2 * 5


def test_grid_update_moves_grids_and_resets_optimiser_state():
    torch.manual_seed(0)
    model = build_model(_config("posekan"), EDGES)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3, amsgrad=True)
    x = 2.0 * torch.randn(64, 16, 2)
    model(x).square().mean().backward()
    opt.step()
    before = out_of_grid_fraction(model, x)
    model.eval()
    with torch.no_grad():
        y0 = model(x)
    splines = [m.spline_weight for m in model.kan_layers().values()]
    assert all(p in opt.state for p in splines)
    assert update_kan_grids(model, x, opt) == len(splines)
    assert not any(p in opt.state for p in splines)
    after = out_of_grid_fraction(model, x)
    assert after < before
    with torch.no_grad():
        y1 = model(x)
    assert (y1 - y0).norm() < 0.5 * y0.norm()  # the function is roughly kept
    model.train()
    opt.zero_grad()
    model(x).square().mean().backward()
    opt.step()  # the optimiser still trains every parameter
    assert all(p in opt.state for p in model.parameters())


def test_grid_update_schedule():
    c = Config(grid_update_every=2, grid_update_until=5)
    assert [e for e in range(1, 9) if grid_update_due(c, e)] == [2, 4]
    assert not any(grid_update_due(Config(), e) for e in range(1, 9))
