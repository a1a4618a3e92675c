"""The flow cache: the frozen front-end's output per frame pair, computed once and read back every epoch.

Layout: ``CACHE_DIR/<settings fingerprint>/<key[:2]>/<key>.flow``. The settings fingerprint
covers everything that changes the flow: backend, RAFT iterations and a hash of the actual RAFT
weights (random 'none' weights differ by seed), DIS preset and resolution. The entry key covers the
two source images (resolved path, size, mtime). An entry is ``MAGIC``, a JSON header (key, shape,
dtype, payload checksum) and float16 flow; anything that does not match is recomputed.
"""

from __future__ import annotations

import hashlib
import json
import os
import struct
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch

from deepvo.runtime.errors import InputError, OutputError
from deepvo.runtime.files import atomic_write_bytes
from deepvo.runtime.model.config import ModelConfig

from .data import read_frame
from .model import FlowFrontEnd, build_flow

CACHE_FORMAT = 1
MAGIC = b"DVOFLOW\x01"
ENTRY_SUFFIX = ".flow"
_HEADER_LEN = struct.Struct("<I")


def quantize_flow(flow: torch.Tensor) -> torch.Tensor:
    """Round flow to float16 and back: what the cache stores, so cached and uncached runs train alike."""
    return flow.to(torch.float16).to(torch.float32)


def _digest(*parts: bytes) -> str:
    h = hashlib.blake2b(digest_size=16)
    for part in parts:
        h.update(part)
    return h.hexdigest()


def flow_fingerprint(config: ModelConfig, flow_state: dict[str, torch.Tensor]) -> str:
    """Hash of every setting that changes the front-end's output at this resolution."""
    settings: dict[str, object] = {
        "format": CACHE_FORMAT,
        "backend": config.flow.backend,
        "width": config.width,
        "height": config.height,
    }
    parts = []
    if config.flow.is_raft:
        settings["iters"] = config.flow.iters
        for name in sorted(flow_state):
            tensor = flow_state[name].detach().cpu().contiguous().reshape(-1)
            parts += [name.encode(), tensor.view(torch.uint8).numpy().tobytes()]
    else:
        settings["dis_preset"] = config.flow.dis_preset
    return _digest(json.dumps(settings, sort_keys=True).encode(), *parts)


def pair_key(path1: Path, path2: Path) -> str:
    """Identity of a frame pair's source images: resolved path, size and mtime of each."""
    parts = []
    for path in (path1, path2):
        stat = os.stat(path)
        parts.append(f"{Path(path).resolve()}|{stat.st_size}|{stat.st_mtime_ns}".encode())
    return _digest(b"\n".join(parts))


class FlowCache:
    """Float16 flow per frame pair on disk, for one front-end configuration."""

    def __init__(self, *, root: str | Path, config: ModelConfig, flow_state: dict[str, torch.Tensor]) -> None:
        self.config = config
        self.fingerprint = flow_fingerprint(config, flow_state)
        self.dir = Path(root) / self.fingerprint
        self.shape = (2, config.height, config.width)
        # Kept on the CPU for recomputing a bad entry inside a data-loader worker; built lazily there.
        self._flow_state = {k: v.detach().cpu() for k, v in flow_state.items()}
        self._flow: FlowFrontEnd | None = None
        self.recomputed = 0
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
            # One name per process: DDP ranks probe the same folder at once, and a shared name
            # let one rank unlink the other's probe before it did.
            probe = self.dir / f".write-probe-{os.getpid()}"
            atomic_write_bytes(probe, b"", sync=False)
            probe.unlink()
        except (OSError, OutputError) as exc:
            raise InputError(
                f"cache dir {root} is not writable ({getattr(exc, 'strerror', None) or exc})"
            ) from None
        settings = {"model": config.to_dict(), "fingerprint": self.fingerprint, "format": CACHE_FORMAT}
        atomic_write_bytes(self.dir / "settings.json", json.dumps(settings, indent=2).encode())

    def __getstate__(self) -> dict:
        # OpenCV's DIS object cannot be pickled (spawned workers); each worker builds its own.
        return {**self.__dict__, "_flow": None}

    def entry_path(self, key: str) -> Path:
        return self.dir / key[:2] / f"{key}{ENTRY_SUFFIX}"

    def _read_header(self, f, key: str) -> dict | None:
        if f.read(len(MAGIC)) != MAGIC:
            return None
        raw = f.read(_HEADER_LEN.size)
        if len(raw) != _HEADER_LEN.size:
            return None
        try:
            header = json.loads(f.read(_HEADER_LEN.unpack(raw)[0]))
        except (ValueError, UnicodeDecodeError):
            return None
        if not isinstance(header, dict):
            return None
        expected = {"key": key, "shape": list(self.shape), "dtype": "float16"}
        if any(header.get(k) != v for k, v in expected.items()):
            return None
        return header

    def is_complete(self, path1: Path, path2: Path) -> bool:
        """Cheap check for the fill pass: header matches and the file holds the whole payload."""
        key = pair_key(path1, path2)
        path = self.entry_path(key)
        try:
            with open(path, "rb") as f:
                if self._read_header(f, key) is None:
                    return False
                payload_start = f.tell()
            return path.stat().st_size - payload_start == 2 * int(np.prod(self.shape))
        except OSError:
            return False

    def read(self, path1: Path, path2: Path) -> np.ndarray | None:
        """The cached (2, H, W) float32 flow, or None when missing, truncated, mismatched or corrupt."""
        key = pair_key(path1, path2)
        try:
            with open(self.entry_path(key), "rb") as f:
                header = self._read_header(f, key)
                if header is None:
                    return None
                payload = f.read()
        except OSError:
            return None
        if len(payload) != 2 * int(np.prod(self.shape)) or _digest(payload) != header.get("checksum"):
            return None
        return np.frombuffer(payload, dtype=np.float16).reshape(self.shape).astype(np.float32)

    def write(self, path1: Path, path2: Path, flow_2hw: torch.Tensor) -> None:
        """Store one (2, H, W) flow atomically."""
        key = pair_key(path1, path2)
        payload = flow_2hw.detach().to(torch.float16).cpu().contiguous().numpy().tobytes()
        header = json.dumps(
            {"key": key, "shape": list(self.shape), "dtype": "float16", "checksum": _digest(payload)}
        ).encode()
        path = self.entry_path(key)
        path.parent.mkdir(exist_ok=True)
        # No fsync per entry: an entry lost to a power cut fails its checksum and is recomputed.
        atomic_write_bytes(path, MAGIC + _HEADER_LEN.pack(len(header)) + header + payload, sync=False)

    def load(self, path1: Path, path2: Path) -> np.ndarray:
        """Cached flow, recomputed on the CPU (and rewritten) when the entry is bad: never trained on."""
        flow = self.read(path1, path2)
        if flow is not None:
            return flow
        if self._flow is None:
            self._flow = build_flow(self.config.flow, load_weights=False)
            self._flow.load_state_dict(self._flow_state)
        frames = [
            torch.from_numpy(read_frame(p, width=self.config.width, height=self.config.height))[None]
            for p in (path1, path2)
        ]
        computed = self._flow(*frames)[0]  # (2, H, W)
        self.write(path1, path2, computed)
        self.recomputed += 1
        return quantize_flow(computed).numpy()

    def fill(
        self,
        sequences: Sequence[Sequence[Path]],
        *,
        flow: FlowFrontEnd,
        device: torch.device,
        batch_pairs: int = 16,
        rank: int = 0,
        world_size: int = 1,
        on_block: Callable[[int, int, int], None] | None = None,
    ) -> int:
        """Compute every missing or incomplete entry of each image sequence's pairs; returns how many were written.

        ``sequences`` holds one list of image paths per sequence, in frame order. Blocks of consecutive
        pairs are dealt round-robin to the ranks, so every rank fills its share of one shared cache.
        ``on_block(done, total, computed)`` reports progress in pairs.
        """
        blocks = [
            (paths, first, min(first + batch_pairs, len(paths) - 1))
            for paths in sequences
            for first in range(0, len(paths) - 1, batch_pairs)
        ]
        total = sum(stop - first for _, first, stop in blocks)
        done = written = 0
        for block_index, (paths, first, stop) in enumerate(blocks):
            done += stop - first
            mine = block_index % world_size == rank
            missing = [i for i in range(first, stop) if mine and not self.is_complete(paths[i], paths[i + 1])]
            if missing:
                lo, hi = missing[0], missing[-1] + 1
                width, height = self.config.width, self.config.height
                frames = np.stack([read_frame(p, width=width, height=height) for p in paths[lo : hi + 1]])
                frames = torch.from_numpy(frames).to(device)  # (hi-lo+1, 3, H, W)
                index = torch.tensor([i - lo for i in missing], device=device)
                flows = flow(frames[index], frames[index + 1])  # (len(missing), 2, H, W)
                for i, flow_2hw in zip(missing, flows):
                    self.write(paths[i], paths[i + 1], flow_2hw)
                written += len(missing)
            if on_block is not None:
                on_block(done, total, len(missing))
        return written
