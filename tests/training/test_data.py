"""Chunks of KITTI sequences: frames, targets, cached flow and the stateful stream sampler."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="needs the train extra: pip install 'deepvo[train]'")

from deepvo.runtime.errors import InputError  # noqa: E402
from deepvo.runtime.model.preprocess import preprocess_frame  # noqa: E402
from deepvo.runtime.poses.formats import read_kitti_poses  # noqa: E402
from deepvo.runtime.poses.se3 import absolute_to_relative  # noqa: E402
from deepvo.training.cache import FlowCache  # noqa: E402
from deepvo.training.data import ChunkDataset, StreamSampler, chunk_starts, open_sequences  # noqa: E402
from deepvo.training.model import DeepVO  # noqa: E402


def test_chunk_starts_tile_the_sequence_with_the_overlap():
    assert chunk_starts(13, chunk_frames=5, overlap=1) == [0, 4, 8]
    assert chunk_starts(12, chunk_frames=5, overlap=1) == [0, 4]  # the tail of 3 frames is no chunk
    assert chunk_starts(9, chunk_frames=5, overlap=3) == [0, 2, 4]
    assert chunk_starts(10, chunk_frames=5, overlap=0) == [0, 5]


def test_sequence_shorter_than_a_chunk_is_an_input_error(synth_data):
    with pytest.raises(InputError, match="shorter than one chunk"):
        open_sequences(synth_data, ["00"], camera=0, chunk_frames=50)


def test_chunks_hold_preprocessed_frames_and_relative_targets(synth_data):
    (seq,) = open_sequences(synth_data, ["00"], camera=0, chunk_frames=5)
    dataset = ChunkDataset(sequences=[seq], chunk_frames=5, overlap=1, width=192, height=64)
    assert len(dataset) == 3
    item = dataset[1]
    assert (item["sequence"], item["start"]) == (0, 4)
    assert item["frames"].shape == (5, 3, 64, 192) and item["frames"].dtype == torch.float32
    image = cv2.imread(str(seq.image_paths[6]), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(item["frames"][2].numpy(), preprocess_frame(image, width=192, height=64))
    poses = read_kitti_poses(synth_data / "poses" / "00.txt")
    np.testing.assert_allclose(item["targets"].numpy(), absolute_to_relative(poses)[4:8], atol=1e-6)


def test_cached_chunks_hold_flow_instead_of_frames(tmp_path, synth_data, dis_config):
    config = dis_config()
    model = DeepVO(config=config)
    seqs = open_sequences(synth_data, ["00"], camera=0, chunk_frames=5)
    cache = FlowCache(root=tmp_path, config=config, flow_state=model.flow.state_dict())
    cache.fill([s.image_paths for s in seqs], flow=model.flow, device=torch.device("cpu"))
    cached = ChunkDataset(sequences=seqs, chunk_frames=5, overlap=1, width=192, height=64, cache=cache)[0]
    plain = ChunkDataset(sequences=seqs, chunk_frames=5, overlap=1, width=192, height=64)[0]
    assert "frames" not in cached and cached["flow"].shape == (4, 2, 64, 192)
    expected = model.flow_pairs(plain["frames"][None])[0]  # (4, 2, 64, 192)
    torch.testing.assert_close(cached["flow"], expected.half().float())
    assert torch.equal(cached["targets"], plain["targets"])


def _fake_dataset(lengths):
    class Items:
        items = [(s, 4 * k) for s, n in enumerate(lengths) for k in range(n)]

        def __len__(self):
            return len(self.items)

    return Items()


@pytest.mark.parametrize("shuffle", [False, True])
def test_stream_sampler_rows_walk_consecutive_chunks(shuffle):
    dataset = _fake_dataset([7, 5, 6])
    sampler = StreamSampler(dataset=dataset, batch_size=3, shuffle=shuffle, seed=1)
    order = list(sampler)
    assert len(order) == len(sampler) == 18 and len(set(order)) == 18  # disjoint streams, 6 chunks each
    batches = [order[i : i + 3] for i in range(0, 18, 3)]
    continued = 0
    for prev, curr in zip(batches, batches[1:]):
        for a, b in zip(prev, curr):
            (sa, starta), (sb, startb) = dataset.items[a], dataset.items[b]
            if sa == sb:
                assert startb == starta + 4  # within a sequence a row never jumps
                continued += 1
            else:
                assert startb == 0  # a row only changes sequence at a sequence's first chunk
    assert continued >= 15 - 4


def test_stream_sampler_shards_ranks_and_reshuffles_per_epoch():
    dataset = _fake_dataset([8, 8])
    ranks = [StreamSampler(dataset=dataset, batch_size=2, num_replicas=2, rank=r, seed=0) for r in (0, 1)]
    seen = [set(sampler) for sampler in ranks]
    assert not seen[0] & seen[1] and len(seen[0] | seen[1]) == 16
    first = list(ranks[0])
    ranks[0].set_epoch(1)
    assert list(ranks[0]) != first


def test_stream_sampler_needs_a_chunk_per_stream():
    with pytest.raises(InputError, match="at least"):
        StreamSampler(dataset=_fake_dataset([3]), batch_size=4)


def test_kitti_clip_chunks_have_the_shapes_and_targets_of_sequence_06(shared_data):
    root = shared_data / "kitti_clip"
    (seq,) = open_sequences(root, ["06"], camera=0, chunk_frames=5)
    assert len(seq) == 51
    dataset = ChunkDataset(sequences=[seq], chunk_frames=5, overlap=1, width=384, height=128)
    assert len(dataset) == 12  # starts 0, 4, ..., 44
    item = dataset[11]
    assert item["start"] == 44
    assert item["frames"].shape == (5, 3, 128, 384)
    frames = item["frames"].numpy()
    assert -1.0 <= frames.min() and frames.max() <= 1.0
    # A gray camera: preprocessing made three equal channels.
    np.testing.assert_array_equal(frames[:, 0], frames[:, 2])
    poses = read_kitti_poses(root / "poses" / "06.txt")  # camera 0's own poses: no frame change
    np.testing.assert_allclose(item["targets"].numpy(), absolute_to_relative(poses)[44:48], atol=1e-6)
    # The car drives forward (+z) about a metre per frame in 06.
    assert np.all(item["targets"][:, 5].numpy() > 0.3)
