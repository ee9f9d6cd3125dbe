import pytest
import torch

from sandwich_rl import SandwichResiduals


def count(module):
    return sum(p.numel() for p in module.parameters())


def test_parameter_counts_match_the_paper():
    assert count(SandwichResiduals(384, 10, 10)) == 99_520
    assert count(SandwichResiduals(384, 0, 10)) == 99_310


@pytest.mark.parametrize(
    "switch, expected",
    [({"action": False}, 99_310), ({"outputs": False}, 49_810), ({"inputs": False}, 49_710)],
)
def test_ablation_counts(switch, expected):
    assert count(SandwichResiduals(384, 10, 10, **switch)) == expected


def test_initial_corrections_are_tiny_and_linear_ones_exactly_zero():
    res = SandwichResiduals(384, 10, 10)
    z_v, z_a, z_p = torch.randn(64, 384), torch.randn(64, 10), torch.randn(64, 10)
    assert torch.equal(res.action_in(z_a, z_p), z_a)
    assert torch.equal(res.proprio_out(z_p), z_p)
    # Last layers start at N(0, (1e-4)^2): a correction of ~4e-4 rms per feature (the max over
    # 24k features reaches ~2e-3, which is why the bound on it is looser).
    for out in (res.visual_in(z_v), res.visual_out(z_v)):
        assert (out - z_v).pow(2).mean().sqrt() < 1e-3
        assert (out - z_v).abs().max() < 3e-3


def test_patch_tokens_are_corrected_per_token():
    res = SandwichResiduals(384, 0, 10)
    with torch.no_grad():
        res.r_v_in.fc2.weight.normal_()
    patches = torch.randn(2, 3, 7, 384)  # (B, T, P, D)
    out = res.visual_in(patches)
    assert out.shape == patches.shape
    torch.testing.assert_close(out[1, 2, 4], res.visual_in(patches[1, 2, 4]))
    z_a = torch.randn(2, 3, 10)
    assert res.action_in(z_a).shape == z_a.shape


def randomised(res):
    with torch.no_grad():
        for p in res.parameters():
            p.normal_(0, 0.3)
    return res


def test_the_defaults_are_the_papers_sizes():
    from sandwich_rl.residuals import ResidualMLP

    assert count(SandwichResiduals()) == 99_520  # 384-d visual, 10-d proprio and action, 64 hidden
    mlp = ResidualMLP(8)
    assert (mlp.fc1.in_features, mlp.fc1.out_features, mlp.fc2.out_features) == (8, 64, 8)
    assert mlp.fc2.weight.std() < 1e-3 and torch.equal(mlp.fc2.bias, torch.zeros(8))


def test_init_std_reaches_both_visual_mlps():
    torch.manual_seed(0)
    res = SandwichResiduals(384, 10, 10, init_std=0.5)
    for mlp in (res.r_v_in, res.r_v_out):
        assert 0.45 < float(mlp.fc2.weight.std()) < 0.55


@pytest.mark.parametrize("switch, off", [({"action": False}, {"action_in"}),
                                         ({"inputs": False}, {"action_in", "visual_in"}),
                                         ({"outputs": False}, {"visual_out", "proprio_out"})])
def test_each_residual_adds_its_correction_and_an_ablated_one_is_the_identity(switch, off):
    torch.manual_seed(0)
    res = randomised(SandwichResiduals(16, 4, 6, hidden=8, **switch))
    z_v, z_p, z_a = torch.randn(2, 3, 16), torch.randn(2, 3, 4), torch.randn(2, 3, 6)  # (B, T, D)
    expected = {
        "visual_in": lambda: z_v + res.r_v_in(z_v), "visual_out": lambda: z_v + res.r_v_out(z_v),
        "proprio_out": lambda: z_p + res.r_p_out(z_p),
        "action_in": lambda: z_a + res.r_a(torch.cat([z_a, z_p], -1)),  # [z_a; z_p] per (B, T) row
    }
    outputs = {"visual_in": res.visual_in(z_v), "visual_out": res.visual_out(z_v),
               "proprio_out": res.proprio_out(z_p), "action_in": res.action_in(z_a, z_p)}
    identity = {"visual_in": z_v, "visual_out": z_v, "proprio_out": z_p, "action_in": z_a}
    for name, out in outputs.items():
        if name in off:
            assert out is identity[name], f"{name} is not the identity without its residual"
        else:
            torch.testing.assert_close(out, expected[name](), rtol=0, atol=0)
            assert not torch.allclose(out, identity[name]), f"{name} added nothing"


def test_without_proprio_the_action_residual_reads_the_action_alone():
    torch.manual_seed(0)
    res = randomised(SandwichResiduals(16, 0, 6, hidden=8))
    z_a = torch.randn(5, 6)
    torch.testing.assert_close(res.action_in(z_a), z_a + res.r_a(z_a), rtol=0, atol=0)
    assert res.r_p_out is None and res.proprio_dim == 0


@pytest.mark.parametrize("switch", [{}, {"outputs": False}, {"inputs": False}])
def test_the_parameter_groups_are_the_linear_and_the_mlp_residuals(switch):
    res = SandwichResiduals(16, 4, 6, hidden=8, **switch)
    ids = lambda params: {id(p) for p in params}  # noqa: E731
    modules = lambda *ms: ids(p for m in ms if m is not None for p in m.parameters())  # noqa: E731
    assert ids(res.linear_parameters()) == modules(res.r_a, res.r_p_out)
    assert ids(res.mlp_parameters()) == modules(res.r_v_in, res.r_v_out)
    assert ids(res.linear_parameters()) | ids(res.mlp_parameters()) == ids(res.parameters())
