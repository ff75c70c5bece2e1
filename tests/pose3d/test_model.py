"""PoseKAN model: shapes, both variants' structure, honest parameter counts, bad input."""

from __future__ import annotations

import pytest
import torch

from examples.pose3d.model import (
    OfficialPoseKANLayer,
    PoseKAN,
    ScalarGRN,
    count_parameters,
    official_code_reported_count,
    post_refinement_mlp,
)
from examples.pose3d.skeleton import H36M_16, H36M_17

TINY = {"hidden": 8, "num_blocks": 1, "layers_per_block": 2, "grid_size": 3, "dropout": 0.2}


def _tiny(variant: str, skeleton=H36M_16, **kw) -> PoseKAN:
    torch.manual_seed(0)
    return PoseKAN(skeleton.edge_index(), skeleton.num_joints, variant=variant, **{**TINY, **kw})


@pytest.mark.parametrize("variant", ["paper", "official"])
@pytest.mark.parametrize("skeleton", [H36M_16, H36M_17])
def test_output_shape_and_finite(variant, skeleton):
    model = _tiny(variant, skeleton)
    y = model(torch.randn(5, skeleton.num_joints, 2))
    assert y.shape == (5, skeleton.num_joints, 3)
    assert torch.isfinite(y).all()


@pytest.mark.parametrize("variant", ["paper", "official"])
def test_every_parameter_gets_a_gradient(variant):
    model = _tiny(variant)
    model(torch.randn(4, 16, 2)).pow(2).sum().backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None]
    assert missing == []


@pytest.mark.parametrize("variant", ["paper", "official"])
def test_dropout_only_in_training(variant):
    model = _tiny(variant, dropout=0.5)
    x = torch.randn(3, 16, 2)
    model.eval()
    assert torch.equal(model(x), model(x))
    model.train()
    assert not torch.equal(model(x), model(x))


def test_wrong_joint_count_is_a_clear_error():
    model = _tiny("paper")
    with pytest.raises(ValueError, match=r"\(B, 16, 2\).*\(2, 17, 2\)"):
        model(torch.randn(2, 17, 2))
    with pytest.raises(ValueError, match="variant"):
        PoseKAN(H36M_16.edge_index(), 16, variant="gcn")


def test_paper_count_matches_the_closed_form():
    # in*out*(G+k+2) + out per KANLinear (base, G+k coefficients, scaler, bias), plus the
    # LayerNorms (2F per block) and the channel-wise GRN (2F).
    F, G, k, blocks, per = 8, 3, 3, 1, 2
    model = _tiny("paper")
    kan = lambda i, o: i * o * (G + k + 2) + o  # noqa: E731
    expected = kan(2, F) + blocks * (per + 1) * kan(F, F) + kan(F, 3) + blocks * 2 * F + 2 * F
    assert count_parameters(model) == expected


def test_full_size_counts_and_the_papers_5_72m():
    edge_index = H36M_16.edge_index()
    official = PoseKAN(edge_index, 16, variant="official")
    assert count_parameters(official) == 4_626_645  # 4.63M, no unused tensors
    breakdown = official_code_reported_count()
    assert breakdown["used"] == 4_626_645
    assert breakdown["reported"] == 5_717_381  # the paper's "5.72M"
    # The refinement MLP is counted from its modules, not added as a literal: its two
    # linear layers (3·2·J -> 1024 -> 2·J), with biases.
    refine = post_refinement_mlp(16)
    linears = [m for m in refine if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [(96, 1024), (1024, 32)]
    assert breakdown["refine_mlp"] == 96 * 1024 + 1024 + 1024 * 32 + 32 == 132_128
    assert (
        official_code_reported_count(num_joints=17)["refine_mlp"]
        == count_parameters(post_refinement_mlp(17))
        == 102 * 1024 + 1024 + 1024 * 34 + 34
    )
    paper = PoseKAN(edge_index, 16, variant="paper")
    assert count_parameters(paper) == 13_844_403  # six untied layers per block


def test_official_block_is_one_tied_layer():
    model = _tiny("official")
    block = model.blocks[0]
    assert isinstance(block.tied, OfficialPoseKANLayer)
    assert not hasattr(block, "layers")
    # Deeper tying (more applications) does not add parameters.
    more = _tiny("official", layers_per_block=5)
    assert count_parameters(more) == count_parameters(model)


def test_official_propagation_matrix():
    adj = torch.zeros(16, 16)
    for c, p in H36M_16.edges():
        adj[c, p] = adj[p, c] = 1.0
    layer = OfficialPoseKANLayer(4, 4, adj, s=0.2, grid_size=3)
    assert torch.allclose(layer.Q, torch.full((16, 16), 1e-6))
    norm = layer.adj_norm
    assert torch.allclose(norm.diagonal(), torch.ones(16))
    deg = adj.sum(1)
    off = ~torch.eye(16, dtype=torch.bool)
    # Left-only normalisation: row i scaled by deg_i^-1/2, so it is not symmetric.
    assert torch.allclose(norm[off], (adj / deg.sqrt()[:, None])[off])
    assert not torch.allclose(norm, norm.T)
    a = 0.2 * (norm + 1e-6)
    a = 0.5 * (a + a.T)
    expected = (0.8 * torch.eye(16) + 0.2 * a) @ a
    assert torch.allclose(layer.propagation_matrix(), expected, atol=1e-7)


def test_official_layer_applies_one_kan_to_both_terms():
    adj = torch.zeros(16, 16)
    for c, p in H36M_16.edges():
        adj[c, p] = adj[p, c] = 1.0
    torch.manual_seed(0)
    layer = OfficialPoseKANLayer(4, 6, adj, grid_size=3)
    h, x0 = torch.randn(2, 16, 4), torch.randn(2, 16, 4)
    p = layer.propagation_matrix()
    expected = layer.kan(p @ h) + layer.kan(x0) + layer.bias
    assert torch.allclose(layer(h, x0), expected, atol=1e-6)


def test_scalar_grn_is_identity_at_init_and_normalises_across_joints():
    grn = ScalarGRN()
    x = torch.randn(3, 16, 5)
    assert torch.equal(grn(x), x)
    assert grn.gamma.shape == (1,) and grn.beta.shape == (1,)
    with torch.no_grad():
        grn.gamma.fill_(1.0)
    gx = x.norm(dim=1, keepdim=True)
    expected = x * gx / (gx.mean(-1, keepdim=True) + 1e-6) + x
    assert torch.allclose(grn(x), expected, atol=1e-6)


def test_hidden_layers_get_the_start_output_as_initial_residual():
    model = _tiny("paper", dropout=0.0).eval()
    seen = {}
    model.start.register_forward_hook(lambda m, a, out: seen.setdefault("start", out))
    model.blocks[0].layers[1].register_forward_hook(
        lambda m, a, kw, out: seen.setdefault("x0", kw["x0"]), with_kwargs=True
    )
    model.end.register_forward_hook(
        lambda m, a, kw, out: seen.setdefault("end_x0", kw["x0"]), with_kwargs=True
    )
    model(torch.randn(2, 16, 2))
    assert seen["x0"].shape[-1] == TINY["hidden"]
    assert torch.equal(seen["x0"], seen["start"])
    assert torch.equal(seen["end_x0"], seen["start"])


def test_kan_layers_are_listed_by_name():
    layers = _tiny("paper").kan_layers()
    assert "start.kan" in layers and "end.kan" in layers
    assert "blocks.0.layers.0.kan" in layers
    assert len(layers) == 1 + (TINY["layers_per_block"] + 1) + 1


def test_paper_variant_is_equivariant_to_the_left_right_swap():
    # The literal paper layer has no joint-specific parameter and the skeleton graph is
    # left/right symmetric: relabelling left and right joints of the input relabels the
    # output the same way. The model cannot tell which side a joint is on.
    model = _tiny("paper").eval()
    perm = H36M_16.flip_permutation()
    x = torch.randn(4, 16, 2)
    assert torch.allclose(model(x[:, perm]), model(x)[:, perm], atol=1e-5)


def test_learnable_modulation_breaks_the_symmetry():
    model = _tiny("paper", learnable_modulation=True).eval()
    conv = model.blocks[0].layers[0]
    assert conv.modulation.shape == (H36M_16.edge_index().shape[1],)
    # 5 layers x 30 directed edges
    assert count_parameters(model) == count_parameters(_tiny("paper")) + 5 * 30
    perm = H36M_16.flip_permutation()
    x = torch.randn(4, 16, 2)
    assert torch.allclose(model(x[:, perm]), model(x)[:, perm], atol=1e-5)  # zero init
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.endswith("modulation"):
                p.uniform_(-0.5, 0.5)
    assert not torch.allclose(model(x[:, perm]), model(x)[:, perm], atol=1e-3)
    with pytest.raises(ValueError, match="paper variant"):
        _tiny("official", learnable_modulation=True)


def test_center_input_makes_the_model_translation_invariant():
    x = torch.randn(3, 16, 2)
    shift = torch.tensor([0.3, -0.2])
    model = _tiny("paper", center_input=True).eval()
    assert torch.allclose(model(x + shift), model(x), atol=1e-5)
    plain = _tiny("paper").eval()
    assert not torch.allclose(plain(x + shift), plain(x), atol=1e-3)
