"""The gather lookup returns torchvision's grid_sample lookup, borders and beyond included."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch", reason="needs the train extra: pip install 'deepvo[train]'")

from torchvision.models.optical_flow import raft_large, raft_small  # noqa: E402
from torchvision.models.optical_flow.raft import CorrBlock  # noqa: E402

from deepvo.export.correlation import GatherCorrBlock, with_gather_lookup  # noqa: E402

# (num_levels, radius): raft_small's and raft_large's correlation blocks.
BLOCKS = {"raft_small": (4, 3), "raft_large": (4, 4)}
# torchvision normalises pixel coordinates to [-1, 1] and grid_sample maps them back, which moves
# a coordinate of size x by a few float32 ulps of x (2e-5 px at x = 240); the gather lookup uses the
# coordinate as given. Times the volume's slope (values of order 1 per pixel) that is up to 2e-5.
ATOL = RTOL = 1e-4


def pyramids(num_levels: int, radius: int, *, h: int, w: int, seed: int):
    """torchvision's block and the gather block, built from the same random feature maps."""
    generator = torch.Generator().manual_seed(seed)
    fmap1, fmap2 = (torch.randn(1, 32, h, w, generator=generator) for _ in range(2))
    reference = CorrBlock(num_levels=num_levels, radius=radius)
    gather = GatherCorrBlock(num_levels=num_levels, radius=radius)
    reference.build_pyramid(fmap1, fmap2)
    gather.build_pyramid(fmap1, fmap2)
    return reference, gather


def border_centroids(h: int, w: int, num_levels: int, radius: int) -> torch.Tensor:
    """(1, 2, h, w) centroids (x, y): exact integers, on each border, just and far beyond, fractional."""
    # Level-0 positions whose level-l images (divided by 2^l) land on, next to and past every border.
    coarsest = 2 ** (num_levels - 1)
    xs = [0.0, -0.5, -1.0, -radius - 1.0, -radius - 2.5, -3.0 * w, w - 1.0, w - 0.5, w, w + radius + 1.5]
    xs += [3.0 * w, (w - 1.0) * coarsest, (w + radius) * coarsest, -(radius + 1.0) * coarsest, 0.37, 5.25]
    ys = [0.0, -0.25, -1.0, -radius - 1.0, -radius - 2.0, -4.0 * h, h - 1.0, h - 0.75, h, h + radius + 2.0]
    ys += [5.0 * h, (h - 1.0) * coarsest, (h + radius + 1) * coarsest, -(radius + 2.0) * coarsest, 1.5, 2.125]
    grid = torch.tensor([[x, y] for x in xs for y in ys])  # (len(xs) * len(ys), 2)
    generator = torch.Generator().manual_seed(1)
    n = h * w
    random = torch.rand(n, 2, generator=generator) * torch.tensor([w + 20.0, h + 20.0]) - 10.0
    coords = torch.cat([grid, random])[:n]  # (h * w, 2)
    return coords.T.reshape(1, 2, h, w)


@pytest.mark.parametrize("name", list(BLOCKS))
@pytest.mark.parametrize("size", [(16, 16), (16, 48), (24, 80)], ids=["16x16", "16x48", "24x80"])
def test_lookup_matches_grid_sample_at_and_beyond_the_borders(name, size):
    num_levels, radius = BLOCKS[name]
    h, w = size
    reference, gather = pyramids(num_levels, radius, h=h, w=w, seed=0)
    coords = border_centroids(h, w, num_levels, radius)
    expected = reference.index_pyramid(coords)
    got = gather.index_pyramid(coords)
    assert got.shape == expected.shape == (1, num_levels * (2 * radius + 1) ** 2, h, w)
    torch.testing.assert_close(got, expected, atol=ATOL, rtol=RTOL)
    # The centroids reach both kinds of sample: wholly outside (zero padding) and inside.
    assert (expected == 0).any() and (expected != 0).float().mean() > 0.05
    assert torch.equal(got[expected == 0], torch.zeros_like(got[expected == 0]))


@pytest.mark.parametrize("name", list(BLOCKS))
def test_lookup_matches_on_random_centroids(name):
    num_levels, radius = BLOCKS[name]
    reference, gather = pyramids(num_levels, radius, h=24, w=32, seed=2)
    generator = torch.Generator().manual_seed(3)
    # Centroids spread well past the borders, at every fractional part.
    coords = torch.rand(1, 2, 24, 32, generator=generator) * 80.0 - 20.0
    torch.testing.assert_close(
        gather.index_pyramid(coords), reference.index_pyramid(coords), atol=ATOL, rtol=RTOL
    )


@pytest.mark.parametrize(("build", "iters"), [(raft_small, 1), (raft_small, 5), (raft_large, 3)])
def test_raft_with_the_gather_lookup_is_raft(build, iters):
    torch.manual_seed(0)
    raft = build(weights=None, progress=False).eval()
    patched = with_gather_lookup(raft)
    assert type(raft.corr_block) is CorrBlock  # the model itself keeps torchvision's block
    assert isinstance(patched.corr_block, GatherCorrBlock)
    assert patched.feature_encoder is raft.feature_encoder and patched.update_block is raft.update_block
    generator = torch.Generator().manual_seed(4)
    image1, image2 = (torch.rand(1, 3, 128, 136, generator=generator) * 2 - 1 for _ in range(2))
    with torch.no_grad():
        expected = raft(image1, image2, num_flow_updates=iters)[-1]
        got = patched(image1, image2, num_flow_updates=iters)[-1]
    torch.testing.assert_close(got, expected, atol=1e-4, rtol=1e-4)
