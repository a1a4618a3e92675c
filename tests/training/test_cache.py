"""The flow cache: what its fingerprint covers, atomic float16 entries, bad entries never read back."""

from __future__ import annotations

import os

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="needs the train extra: pip install 'deepvo[train]'")

from deepvo.runtime.errors import InputError  # noqa: E402
from deepvo.runtime.model.config import FlowConfig  # noqa: E402
from deepvo.training.cache import FlowCache, flow_fingerprint, pair_key  # noqa: E402
from deepvo.training.data import open_sequences  # noqa: E402
from deepvo.training.model import DeepVO  # noqa: E402


@pytest.fixture
def pair(tmp_path, synth_data):
    """Copies of two synthetic frames, so the test may touch them."""
    (seq,) = open_sequences(synth_data, ["00"], camera=0, chunk_frames=5)
    paths = []
    for i in (0, 1):
        path = tmp_path / f"frame{i}.png"
        path.write_bytes(seq.image_paths[i].read_bytes())
        paths.append(path)
    return paths


def test_fingerprint_covers_backend_settings_and_resolution(dis_config, raft_config):
    dis = dis_config()
    assert flow_fingerprint(dis, {}) == flow_fingerprint(dis_config(), {})
    assert flow_fingerprint(dis, {}) != flow_fingerprint(dis_config(width=200), {})
    assert flow_fingerprint(dis, {}) != flow_fingerprint(
        dis_config(flow=FlowConfig(backend="dis", dis_preset="fast")), {}
    )
    # RAFT iterations do not change DIS, so they do not split its cache.
    assert flow_fingerprint(dis, {}) == flow_fingerprint(
        dis_config(flow=FlowConfig(backend="dis", iters=3)), {}
    )

    raft = raft_config()
    torch.manual_seed(0)
    weights_a = DeepVO(config=raft).flow.state_dict()
    torch.manual_seed(1)
    weights_b = DeepVO(config=raft).flow.state_dict()
    fp = flow_fingerprint(raft, weights_a)
    assert fp == flow_fingerprint(raft, {k: v.clone() for k, v in weights_a.items()})
    assert fp != flow_fingerprint(raft, weights_b)  # 'none' weights differ by seed
    assert fp != flow_fingerprint(
        raft_config(flow=FlowConfig(backend="raft_small", iters=3, weights="none")), weights_a
    )


def test_pair_key_follows_the_source_images(pair):
    key = pair_key(*pair)
    assert pair_key(*pair) == key
    assert pair_key(pair[1], pair[0]) != key
    stat = pair[0].stat()
    os.utime(pair[0], ns=(stat.st_atime_ns, stat.st_mtime_ns + 10**9))
    assert pair_key(*pair) != key


def test_entries_round_trip_as_float16(tmp_path, pair, dis_config):
    cache = FlowCache(root=tmp_path / "cache", config=dis_config(), flow_state={})
    flow = torch.randn(2, 64, 192) * 20
    assert cache.read(*pair) is None and not cache.is_complete(*pair)
    cache.write(*pair, flow)
    assert cache.is_complete(*pair)
    np.testing.assert_array_equal(cache.read(*pair), flow.half().float().numpy())
    assert not list(cache.dir.rglob("*.tmp"))  # the atomic write left no temporary behind


def test_truncated_mismatched_and_corrupt_entries_are_rejected(tmp_path, pair, dis_config):
    cache = FlowCache(root=tmp_path / "cache", config=dis_config(), flow_state={})
    cache.write(*pair, torch.ones(2, 64, 192))
    path = cache.entry_path(pair_key(*pair))
    good = path.read_bytes()

    path.write_bytes(good[:-1])
    assert not cache.is_complete(*pair) and cache.read(*pair) is None

    flipped = bytearray(good)
    flipped[-1] ^= 0xFF
    path.write_bytes(bytes(flipped))
    assert cache.is_complete(*pair)  # the cheap check cannot see it ...
    assert cache.read(*pair) is None  # ... the checksum does

    other = FlowCache(root=tmp_path / "cache", config=dis_config(width=200), flow_state={})
    other_path = other.entry_path(pair_key(*pair))
    other_path.parent.mkdir(parents=True, exist_ok=True)
    other_path.write_bytes(good)  # an entry of another shape where this cache looks
    assert other.read(*pair) is None


def test_load_recomputes_a_bad_entry_with_the_same_front_end(tmp_path, pair, dis_config):
    config = dis_config()
    model = DeepVO(config=config)
    cache = FlowCache(root=tmp_path / "cache", config=config, flow_state=model.flow.state_dict())
    cache.write(*pair, torch.zeros(2, 64, 192))
    path = cache.entry_path(pair_key(*pair))
    path.write_bytes(path.read_bytes()[:-4])

    flow = cache.load(*pair)
    assert cache.recomputed == 1
    assert np.abs(flow).max() > 0  # the real flow, not the zeros the broken entry held
    np.testing.assert_array_equal(cache.read(*pair), flow)  # and it was written back


def test_an_unwritable_cache_dir_is_an_input_error(tmp_path, dis_config):
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(InputError, match="not writable"):
        FlowCache(root=blocker / "cache", config=dis_config(), flow_state={})


def test_two_ranks_opening_one_cache_at_once_both_pass_the_write_probe(tmp_path, monkeypatch, dis_config):
    # DDP ranks open the same cache folder together. Interleave them as they raced under torchrun:
    # rank 1 writes and removes its probe while rank 0 is between writing and removing its own.
    import deepvo.training.cache as cache_module

    config = dis_config()
    state = DeepVO(config=config).flow.state_dict()
    real_write = cache_module.atomic_write_bytes
    other_rank = []

    def write_then_let_the_other_rank_probe(path, data, **kwargs):
        real_write(path, data, **kwargs)
        if path.name.startswith(".write-probe") and not other_rank:
            other_rank.append(True)
            with monkeypatch.context() as m:
                other_pid = os.getpid() + 1
                m.setattr(cache_module.os, "getpid", lambda: other_pid)
                FlowCache(root=tmp_path, config=config, flow_state=state)

    monkeypatch.setattr(cache_module, "atomic_write_bytes", write_then_let_the_other_rank_probe)
    cache = FlowCache(root=tmp_path, config=config, flow_state=state)
    assert other_rank and not list(cache.dir.glob(".write-probe*"))
