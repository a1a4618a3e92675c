"""KITTI sequences cut into chunks of consecutive frames, and the samplers that batch them.

A chunk of ``n`` frames gives ``n - 1`` frame pairs and as many targets: the relative motions
``T_prev_curr`` as 6-vectors (runtime.geometry.absolute_to_relative), in the chosen camera's frame.
Consecutive chunks share ``overlap`` frames; with overlap 1 they tile a sequence's pairs exactly.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from deepvo.runtime.errors import InputError
from deepvo.runtime.files import read_image
from deepvo.runtime.model.preprocess import preprocess_frame
from deepvo.runtime.poses.se3 import absolute_to_relative
from deepvo.runtime.sources.kitti import open_sequence

from .augment import PhotometricAugmentation, augment_frames, mirror_flow, mirror_frames, mirror_motions


def read_frame(path: str | Path, *, width: int, height: int) -> np.ndarray:
    """An image file -> (3, height, width) float32 RGB in [-1, 1], the runtime's preprocessing."""
    image = read_image(Path(path))
    if image is None:
        raise InputError(f"{path}: unreadable image")
    return preprocess_frame(image, width=width, height=height)


@dataclass(frozen=True)
class SequenceData:
    """One training sequence: its frames and ground truth in the training camera's frame."""

    name: str
    image_paths: tuple[Path, ...]
    poses_world_cam: np.ndarray  # (N, 4, 4)
    motions_6: np.ndarray  # (N-1, 6) float32 [yaw, pitch, roll, tx, ty, tz] of T_prev_curr

    def __len__(self) -> int:
        return len(self.image_paths)


def open_sequences(
    data: str | Path, names: Sequence[str], *, camera: int, chunk_frames: int
) -> list[SequenceData]:
    """Open each named sequence of a KITTI folder; each must hold ground truth and at least one chunk."""
    if not str(data):
        raise InputError("no data folder given; expected --data DIR (a KITTI odometry layout)")
    sequences = []
    for name in names:
        kitti = open_sequence(data, name, camera=camera, require_poses=True)
        if len(kitti) < chunk_frames:
            raise InputError(
                f"sequence {name} in {data} has {len(kitti)} frames, shorter than one chunk of {chunk_frames}"
            )
        motions = absolute_to_relative(kitti.poses_world_cam).astype(np.float32)
        sequences.append(SequenceData(name, kitti.image_paths, kitti.poses_world_cam, motions))
    return sequences


def chunk_starts(n_frames: int, *, chunk_frames: int, overlap: int) -> list[int]:
    """First frame of each whole chunk; the tail shorter than a chunk is left out."""
    stride = chunk_frames - overlap
    return list(range(0, n_frames - chunk_frames + 1, stride))


class PairFlows(Protocol):
    """What the dataset needs of a flow cache (training.cache.FlowCache): the flow of one frame pair."""

    def load(self, path1: Path, path2: Path) -> np.ndarray:
        """(2, H, W) float32 flow from the first image to the second."""
        ...


class ChunkDataset(Dataset):
    """Chunks of every sequence in order: frames (or cached flow) and their n-1 target motions."""

    def __init__(
        self,
        *,
        sequences: list[SequenceData],
        chunk_frames: int,
        overlap: int,
        width: int,
        height: int,
        cache: PairFlows | None = None,
        augment: PhotometricAugmentation | None = None,
        mirror: float = 0.0,
    ) -> None:
        if cache is not None and augment is not None and augment.enabled:
            raise InputError("augmented frames need their flow computed; expected no flow cache with augment")
        self.sequences = sequences
        self.chunk_frames = chunk_frames
        self.width, self.height = width, height
        self.cache = cache
        self.augment = augment
        self.mirror = mirror
        # (sequence index, first frame), sequence by sequence: the stream sampler relies on this order.
        self.items = [
            (s, start)
            for s, seq in enumerate(sequences)
            for start in chunk_starts(len(seq), chunk_frames=chunk_frames, overlap=overlap)
        ]

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor | int]:
        s, start = self.items[index]
        seq = self.sequences[s]
        stop = start + self.chunk_frames
        # torch's generator: seeded per epoch in the loop and per worker by the DataLoader.
        mirrored = self.mirror > 0 and float(torch.rand(())) < self.mirror
        targets = seq.motions_6[start : stop - 1]  # (T, 6)
        item: dict[str, torch.Tensor | int] = {
            "sequence": s,
            "start": start,
            "mirrored": mirrored,
            "targets": torch.from_numpy(mirror_motions(targets) if mirrored else targets),
        }
        paths = seq.image_paths[start:stop]
        if self.cache is not None:
            flows = np.stack([self.cache.load(a, b) for a, b in zip(paths[:-1], paths[1:])])  # (T, 2, H, W)
            item["flow"] = torch.from_numpy(mirror_flow(flows) if mirrored else flows)
        else:
            frames = np.stack([read_frame(p, width=self.width, height=self.height) for p in paths])
            if self.augment is not None and self.augment.enabled:
                rng = np.random.default_rng(int(torch.randint(2**62, (1,))))
                frames = augment_frames(frames, self.augment, rng)
            item["frames"] = torch.from_numpy(mirror_frames(frames) if mirrored else frames)  # (T+1, 3, H, W)
        return item


class StreamSampler(Sampler[int]):
    """Batches of B parallel streams: row b of each batch is the chunk after row b of the previous one.

    The chunk list (sequences in order, chunks in order within each) is cut into ``B * replicas``
    equal stretches; each rank takes B of them and walks them side by side, so the LSTM state of a
    row can be carried to the next batch. Only a stretch's first chunk and a chunk that starts a new
    sequence inside a stretch break continuity (the loop sees that from the chunk ids). With
    ``shuffle`` the sequence order and the cut points change every epoch.
    """

    def __init__(
        self,
        *,
        dataset: ChunkDataset,
        batch_size: int,
        num_replicas: int = 1,
        rank: int = 0,
        shuffle: bool = True,
        seed: int = 0,
    ) -> None:
        self.dataset = dataset
        self.batch_size = batch_size
        self.num_replicas = num_replicas
        self.rank = rank
        self.shuffle = shuffle
        self.seed = seed
        self.epoch = 0
        self.stretch_chunks = len(dataset) // (batch_size * num_replicas)
        if self.stretch_chunks == 0:
            raise InputError(
                f"stateful training needs at least batch size x processes = {batch_size * num_replicas} chunks, "
                f"got {len(dataset)}; lower --batch-size or add frames"
            )

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def streams(self) -> list[list[int]]:
        """This rank's B streams of dataset indices, each a run of consecutive chunks."""
        order = list(range(len(self.dataset)))
        if self.shuffle:
            g = torch.Generator().manual_seed(self.seed + self.epoch)
            by_sequence: dict[int, list[int]] = {}
            for i, (s, _) in enumerate(self.dataset.items):
                by_sequence.setdefault(s, []).append(i)
            groups = list(by_sequence.values())
            order = [i for k in torch.randperm(len(groups), generator=g).tolist() for i in groups[k]]
            shift = int(torch.randint(len(order), (1,), generator=g))
            order = order[shift:] + order[:shift]
        L = self.stretch_chunks
        first = self.rank * self.batch_size
        return [order[(first + b) * L : (first + b + 1) * L] for b in range(self.batch_size)]

    def __iter__(self) -> Iterator[int]:
        streams = self.streams()
        for t in range(self.stretch_chunks):
            for stream in streams:
                yield stream[t]

    def __len__(self) -> int:
        return self.stretch_chunks * self.batch_size
