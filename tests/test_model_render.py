"""SDF rendering and the losses on analytic fields (a plane, two planes, a sphere)."""

import math

import pytest
import torch

from slc2.model.field import FieldConfig, SceneField, oneblob
from slc2.model.losses import LossWeights, sdf_losses, slam_losses
from slc2.model.render import render_along_rays, sdf_to_weights

TR = 0.1


def plane_sdf(t, d):
    """SDF (truncation units) along a ray hitting a plane at depth d, head-on: (d - t) / tr."""
    return (d - t) / TR


def test_plane_depth_is_recovered():
    t = torch.linspace(0.0, 3.0, 301).expand(4, -1).contiguous()
    d = torch.tensor([0.7, 1.0, 1.55, 2.3])
    w = sdf_to_weights(plane_sdf(t, d[:, None]), t, sharpness=0.1, truncation=TR)
    assert torch.allclose(w.sum(1), torch.ones(4), atol=1e-5)
    out = render_along_rays(w, t, {"rgb": torch.ones(4, 301, 3) * 0.25})
    assert torch.allclose(out["depth"], d, atol=5e-3)
    assert torch.allclose(out["rgb"], torch.full((4, 3), 0.25), atol=1e-5)
    assert (out["depth_var"] < 0.01).all()


def test_second_surface_does_not_bleed_through():
    # A wall from 1.0 to 1.2 and a second wall at 1.5: the weights after the first crossing plus one
    # truncation are cut, so neither the wall's back face nor the second wall pulls the depth.
    t = torch.linspace(0.0, 3.0, 301)[None]
    sdf = torch.where(t < 1.1, (1.0 - t) / TR, torch.where(t < 1.35, (t - 1.2) / TR, (1.5 - t) / TR))
    w = sdf_to_weights(sdf, t, 0.1, TR)
    depth = (w * t).sum(1)
    assert abs(float(depth) - 1.0) < 0.01
    assert float(w[t > 1.1 + 1e-6].sum()) == 0.0


def test_sphere_depth_matches_ray_intersection():
    # Unit-free check: rays from the origin towards a sphere of radius 0.5 centred at (0, 0, 2).
    c, r = torch.tensor([0.0, 0.0, 2.0]), 0.5
    angles = torch.tensor([0.0, 0.1, 0.2])
    dirs = torch.stack([torch.sin(angles), torch.zeros(3), torch.cos(angles)], 1)  # unit directions
    t = torch.linspace(0.0, 4.0, 801).expand(3, -1).contiguous()
    pts = dirs[:, None] * t[..., None]
    sdf = ((pts - c).norm(dim=-1) - r) / TR
    out = render_along_rays(sdf_to_weights(sdf, t, 0.1, TR), t, {})
    b = (dirs @ c)
    exact = b - torch.sqrt(b * b - (c @ c - r * r))
    assert torch.allclose(out["depth"], exact, atol=0.01)


def test_ray_without_surface_renders_nothing():
    # Deep in free space every weight underflows: the ray renders ~0 depth and colour, finite (Co-SLAM's
    # behaviour), and a ray near a surface still sums to 1.
    t = torch.linspace(0, 1, 50)[None]
    w = sdf_to_weights(torch.ones(1, 50) * 5.0, t, 0.1, TR)
    assert torch.isfinite(w).all() and float(w.sum()) < 1e-6
    w2 = sdf_to_weights(torch.ones(1, 50) * 0.05, t, 0.1, TR)
    assert abs(float(w2.sum()) - 1.0) < 1e-4


def test_sdf_losses_vanish_on_the_exact_field_and_grow_off_it():
    t = torch.linspace(0.0, 3.0, 64).expand(8, -1).contiguous()
    d = torch.linspace(0.8, 2.0, 8)
    exact = torch.clamp((d[:, None] - t) / TR, max=1.0)  # free space = 1, band = (d - t) / tr
    fs, near = sdf_losses(exact, t, d, TR)
    assert float(fs) < 1e-12 and float(near) < 1e-12
    fs2, near2 = sdf_losses(exact + 0.3, t, d, TR)
    assert float(fs2) > 1e-3 and float(near2) > 1e-5
    # Rays without depth contribute nothing to either term.
    fs3, near3 = sdf_losses(exact + 0.3, t, torch.zeros(8), TR)
    assert float(fs3) == 0.0 and float(near3) == 0.0


def test_sdf_losses_balance_by_counts():
    # Co-SLAM's balancing: fs weight = 1 - n_fs / n, sdf weight = 1 - n_sdf / n.
    t = torch.tensor([[0.1, 0.2, 0.3, 0.95, 1.0, 1.05]])
    d = torch.tensor([1.0])
    sdf = torch.zeros(1, 6)
    fs, near = sdf_losses(sdf, t, d, TR)
    n_fs, n_sdf = 3, 3
    assert math.isclose(float(fs), (3 * 1.0) / 6 * (1 - n_fs / 6), rel_tol=1e-6)
    expected_near = sum((tt - 1.0) ** 2 for tt in (0.95, 1.0, 1.05)) / 6 * (1 - n_sdf / 6)
    assert math.isclose(float(near), expected_near, rel_tol=1e-5)


def test_semantic_loss_ignores_unknown_labels():
    r = 6
    rendered = {"rgb": torch.rand(r, 3), "depth": torch.ones(r), "logits": torch.randn(r, 4)}
    sdf, t = torch.zeros(r, 5), torch.linspace(0.5, 1.5, 5).expand(r, -1)
    labels = torch.tensor([0, 1, -1, 3, -1, 2])
    _, terms = slam_losses(rendered, sdf, t, {"rgb": torch.rand(r, 3), "depth": torch.ones(r), "labels": labels},
                           LossWeights(), TR)
    known = labels >= 0
    ref = torch.nn.functional.cross_entropy(rendered["logits"][known], labels[known])
    assert torch.allclose(terms["sem"], ref)
    # All unknown: no semantic term at all.
    _, terms2 = slam_losses(rendered, sdf, t, {"rgb": torch.rand(r, 3), "depth": torch.ones(r),
                                                "labels": torch.full((r,), -1)}, LossWeights(), TR)
    assert "sem" not in terms2


def test_oneblob_peaks_at_the_bin_of_the_coordinate():
    u = torch.tensor([[0.03, 0.5, 0.97]])
    code = oneblob(u, 16).reshape(3, 16)
    assert code.argmax(1).tolist() == [0, 8, 15] or code.argmax(1).tolist() == [0, 7, 15]
    assert (code <= 1.0).all() and (code >= 0).all()
    # Neighbouring bins share the blob: the code varies smoothly with the coordinate.
    assert float(code[1, 7]) > 0.5 and float(code[1, 9]) > 0.1


def test_field_shapes_and_semantic_head():
    bounds = [[0, 0, 0], [2, 2, 2]]
    f = SceneField(FieldConfig(n_classes=5, log2_hashmap_size=12, n_levels=4), bounds)
    out = f(torch.rand(10, 3) * 2)
    assert out["sdf"].shape == (10,) and out["rgb"].shape == (10, 3) and out["logits"].shape == (10, 5)
    assert ((out["rgb"] >= 0) & (out["rgb"] <= 1)).all()
    f0 = SceneField(FieldConfig(n_classes=0, log2_hashmap_size=12, n_levels=4), bounds)
    assert "logits" not in f0(torch.rand(10, 3))
    # Points are normalised by the bounds.
    assert torch.allclose(f.normalise(torch.tensor([[1.0, 2.0, 0.0]])), torch.tensor([[0.5, 1.0, 0.0]]))


@pytest.mark.parametrize("shift", [0.0, 0.4])
def test_field_fits_a_plane_and_renders_its_depth(shift):
    """A tiny fit: SDF supervision of a plane z = 1 + shift; the rendered depth then finds it."""
    torch.manual_seed(0)
    f = SceneField(FieldConfig(log2_hashmap_size=12, n_levels=6, voxel_size=0.1), [[-1, -1, 0], [1, 1, 2]])
    opt = torch.optim.Adam(f.parameters(), lr=1e-2)
    d = 1.0 + shift
    for _ in range(300):
        x = torch.rand(512, 3) * torch.tensor([2.0, 2.0, 2.0]) - torch.tensor([1.0, 1.0, 0.0])
        target = torch.clamp((d - x[:, 2]) / TR, -1, 1)
        loss = ((f.sdf(x) - target) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    t = torch.linspace(0.05, 1.95, 96).expand(16, -1).contiguous()
    xy = torch.rand(16, 2) - 0.5
    pts = torch.cat([xy[:, None].expand(-1, 96, -1), t[..., None]], -1)
    with torch.no_grad():
        sdf = f.sdf(pts.reshape(-1, 3)).reshape(16, 96)
    depth = render_along_rays(sdf_to_weights(sdf, t, 0.1, TR), t, {})["depth"]
    assert (depth - d).abs().max() < 0.03


def test_rgb_missing_weights_rays_without_depth():
    r = 4
    rendered = {"rgb": torch.zeros(r, 3), "depth": torch.ones(r)}
    sdf, t = torch.zeros(r, 5), torch.linspace(0.5, 1.5, 5).expand(r, -1)
    target = {"rgb": torch.ones(r, 3), "depth": torch.tensor([1.0, 1.0, 0.0, 0.0])}
    _, plain = slam_losses(rendered, sdf, t, target, LossWeights(), TR)
    _, co = slam_losses(rendered, sdf, t, target, LossWeights(rgb_missing=0.05), TR)
    assert torch.isclose(plain["rgb"], torch.tensor(1.0))
    # Co-SLAM: mse(rgb * w, target * w), w = 0.05 where depth is missing: (2 * 1 + 2 * 0.05^2) / 4 per channel.
    assert torch.isclose(co["rgb"], torch.tensor((2 + 2 * 0.05**2) / 4))


def test_field_on_no_points_gives_empty_heads():
    # A run whose mesh came out empty colours no vertices: the field must take [0, 3] points.
    from slc2.model.field import FieldConfig, SceneField

    field = SceneField(FieldConfig(n_classes=4), [[0.0, 0, 0], [2, 2, 2]])
    out = field(torch.zeros(0, 3))
    assert out["sdf"].shape == (0,) and out["rgb"].shape == (0, 3) and out["logits"].shape == (0, 4)
