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
