"""RAFT's correlation lookup as gathers, for the exported flow graph only (training keeps torchvision's).

torchvision's ``CorrBlock.index_pyramid`` samples each pyramid level with ``grid_sample`` on an
(h*w, 1, H, W) volume. In ONNX that becomes a ``GridSample`` that onnxruntime's CPU kernel runs on
one thread (it parallelises over channels, here one) plus about eight small arithmetic nodes per
level and iteration from torchvision's coordinate normalisation; together about 60 % of the
exported raft_small graph's kernel time.

The lookup needs no general sampler: the (2r+1)^2 points around a centroid are integer offsets of
it, so they share one fractional part per level. Every point then interpolates between the same
(2r+2)^2 integers around ``floor(centroid)``. The levels are zero-padded and laid end to end once
per frame pair, by one matmul with the pooled and padded second feature map (``build_pyramid``), so
one ``GatherElements`` per iteration fetches every level's window and one bilinear blend weights
them all. Zero padding and the clamped window start reproduce
``grid_sample(padding_mode="zeros", align_corners=True)`` for centroids inside, on or beyond the
border. (A NaN centroid, which torchvision turns into NaN features, has no index to gather.)
"""

from __future__ import annotations

import math

import torch
from torch import Tensor
from torch.nn import functional as F
from torchvision.models.optical_flow.raft import RAFT, CorrBlock


class GatherCorrBlock(CorrBlock):
    """``CorrBlock`` whose ``index_pyramid`` gathers windows instead of calling ``grid_sample``; same outputs."""

    def build_pyramid(self, fmap1: Tensor, fmap2: Tensor) -> None:
        """torchvision's pyramid, every level zero-padded, transposed and laid end to end in one row per pixel.

        torchvision averages the (h*w, H, W) correlation volume over 2x2 cells of fmap2's pixels for
        each coarser level. Correlation is linear in fmap2, so that is the correlation with fmap2
        averaged over the same cells (equal up to float rounding), and zero-padded fmap2 pixels
        correlate to exactly zero. So one matmul with fmap2 pooled, padded and transposed (maps of
        the features' size) writes the whole padded, x-major pyramid; building it from the volume
        took Pad, Transpose and Concat nodes of the volume's size, about 28 ms of the raft_small
        update graph's 126 ms at 640x192 on onnxruntime's CPU kernels.
        """
        if fmap1.shape != fmap2.shape:
            raise ValueError(
                f"expected feature maps of one shape, got {tuple(fmap1.shape)} and {tuple(fmap2.shape)}"
            )
        min_size = 2 * 2 ** (self.num_levels - 1)  # the coarsest level keeps at least 2 pixels a side
        if min(fmap1.shape[-2:]) < min_size:
            raise ValueError(
                f"expected feature maps of at least {min_size}x{min_size} for {self.num_levels} "
                f"pyramid levels, got {tuple(fmap1.shape[-2:])}"
            )
        channels = fmap1.shape[1]
        r = self.radius
        # The window runs from floor(x) - r to floor(x) + r + 1 and its start is clamped to
        # [-(r + 2), size + r] (a window wholly outside holds only zeros either way), so it reaches
        # up to 2r + 2 pixels beyond each border, and every pixel it reads there must be zero.
        pad = side = 2 * r + 2  # side: one more than the 2r + 1 offsets, for the bilinear neighbours
        # Columns outer, so a window comes out x-major, the order of torchvision's offsets. Each
        # column gets zeros above it only: a window reading below a column reads the top of the
        # next one. Only level 0 gets zero columns on its left: a coarser level's window reaching
        # left reads the zero columns on the right of the finer level before it, which are longer.
        # A last run of zeros lets the coarsest level's last column read below itself.
        keys, low, high, stride, base, window = [], [], [], [], [], []
        offset = 0
        level = fmap2
        for k in range(self.num_levels):
            if k:
                level = F.avg_pool2d(level, kernel_size=2, stride=2)  # torchvision's pooling of the volume
            level_h, level_w = level.shape[-2:]
            left = pad if k == 0 else 0
            column = level_h + pad
            keys.append(F.pad(level, (left, pad, pad, 0)).transpose(2, 3).flatten(2))  # (B, C, W_p * column)
            low.append([-(r + 2), -(r + 2)])
            high.append([level_w + r, level_h + r])
            stride.append([column, 1])
            # Flat index of the clamped window start (x0, y0): the level's column 0, then (x0 - r)
            # columns and (y0 - r) rows below its zeros.
            base.append(offset + left * column - r * column + (pad - r))
            window.append([i * column + j for i in range(side) for j in range(side)])
            offset += keys[-1].shape[2]
        keys.append(fmap2.new_zeros(fmap2.shape[0], channels, pad))
        queries = fmap1.flatten(2).transpose(1, 2)  # (B, h * w, C)
        corr = torch.matmul(queries, torch.cat(keys, 2))  # (B, h * w, sum of W_p * H_p)
        # torchvision's scaling, after the product as there.
        self.flat_pyramid = (corr / math.sqrt(channels)).flatten(0, 1)  # (N = B * h * w, sum of W_p * H_p)
        device = fmap1.device
        self.level_scale = torch.tensor([0.5**k for k in range(self.num_levels)], device=device)[:, None]
        self.start_low = torch.tensor(low, dtype=torch.float32, device=device)  # (L, 2)
        self.start_high = torch.tensor(high, dtype=torch.float32, device=device)  # (L, 2)
        self.start_stride = torch.tensor(stride, device=device)  # (L, 2)
        self.start_base = torch.tensor(base, device=device)  # (L,)
        self.window_offsets = torch.tensor(window, device=device)  # (L, side^2)

    def index_pyramid(self, centroids_coords: Tensor) -> Tensor:
        """(B, 2, h, w) centroids (x, y) in level-0 pixels -> (B, levels * (2r+1)^2, h, w) correlation features."""
        levels, side = self.num_levels, 2 * self.radius + 2
        batch_size, _, h, w = centroids_coords.shape
        coords = centroids_coords.permute(0, 2, 3, 1).reshape(batch_size * h * w, 1, 2)  # (N, 1, 2) as (x, y)
        xy = coords * self.level_scale  # (N, L, 2): the centroid in each level's pixels
        start = torch.floor(xy)
        fraction = xy - start  # (N, L, 2): shared by every point of a level's window
        start = torch.minimum(torch.maximum(start, self.start_low), self.start_high).long()
        first = (start * self.start_stride).sum(-1) + self.start_base  # (N, L)
        index = (first[:, :, None] + self.window_offsets).flatten(1)  # (N, L * side^2)
        window = torch.gather(self.flat_pyramid, 1, index).view(-1, levels, side, side)  # (N, L, x, y)
        fx = fraction[:, :, 0, None, None]  # (N, L, 1, 1)
        fy = fraction[:, :, 1, None, None]
        blend_x = window[:, :, :-1] + fx * (window[:, :, 1:] - window[:, :, :-1])  # (N, L, 2r+1, side)
        blended = blend_x[..., :-1] + fy * (blend_x[..., 1:] - blend_x[..., :-1])  # (N, L, 2r+1, 2r+1)
        corr_features = blended.reshape(batch_size, h, w, self.out_channels)
        return corr_features.permute(0, 3, 1, 2).contiguous()  # (B, levels * (2r+1)^2, h, w)


def with_gather_lookup(raft: RAFT) -> RAFT:
    """A RAFT sharing ``raft``'s modules and weights whose correlation block gathers; ``raft`` is untouched."""
    corr = raft.corr_block
    return RAFT(
        feature_encoder=raft.feature_encoder,
        context_encoder=raft.context_encoder,
        corr_block=GatherCorrBlock(num_levels=corr.num_levels, radius=corr.radius),
        update_block=raft.update_block,
        mask_predictor=raft.mask_predictor,
    ).eval()
