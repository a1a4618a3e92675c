"""What an ONNX file says about itself, read from its protobuf wire format without the onnx package.

The runtime depends on onnxruntime only, which loads a graph's external-data files itself but
does not say which. To hash every file a graph reads, the contract needs those locations, and to
check a graph against its manifest it needs the graph's ``metadata_props``. Both are a few fields
deep in the ``ModelProto``; this walks just those fields and jumps over everything else (weights
included), so a large graph costs one read and a pass over its structure.

Field numbers (onnx/onnx.proto3): ModelProto graph=7, metadata_props=14, functions=25;
GraphProto node=1, initializer=5, sparse_initializer=15; NodeProto attribute=5; AttributeProto
t=5, g=6, tensors=10, graphs=11, sparse_tensor=22, sparse_tensors=23; FunctionProto node=7;
SparseTensorProto values=1, indices=2; TensorProto external_data=13;
StringStringEntryProto key=1, value=2.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import ContractError

_VARINT, _FIXED64, _BYTES, _FIXED32 = 0, 1, 2, 5
# Nesting deeper than this (subgraphs in subgraphs ...) is not a graph anyone exports.
MAX_DEPTH = 64


@dataclass(frozen=True)
class GraphScan:
    """The external-data locations a graph's tensors name, and its metadata_props."""

    external_files: tuple[str, ...]
    metadata: dict[str, str] = field(default_factory=dict)


class _Malformed(Exception):
    pass


def _varint(buf: memoryview, pos: int, end: int) -> tuple[int, int]:
    result = shift = 0
    while True:
        if pos >= end or shift > 63:
            raise _Malformed("truncated varint")
        byte = buf[pos]
        pos += 1
        result |= (byte & 0x7F) << shift
        if byte < 0x80:
            return result, pos
        shift += 7


def _fields(buf: memoryview, start: int, end: int) -> Iterator[tuple[int, int, int]]:
    """(field number, start, end) of each length-delimited field in ``buf[start:end]``; others are skipped."""
    pos = start
    while pos < end:
        key, pos = _varint(buf, pos, end)
        number, wire = key >> 3, key & 7
        if wire == _VARINT:
            _, pos = _varint(buf, pos, end)
        elif wire == _FIXED64:
            pos += 8
        elif wire == _FIXED32:
            pos += 4
        elif wire == _BYTES:
            length, pos = _varint(buf, pos, end)
            if pos + length > end:
                raise _Malformed("a field runs past its message")
            yield number, pos, pos + length
            pos += length
        else:
            raise _Malformed(f"unsupported wire type {wire}")
    if pos != end:
        raise _Malformed("a field runs past its message")


def _entry(buf: memoryview, start: int, end: int) -> tuple[str, str]:
    key = value = ""
    for number, s, e in _fields(buf, start, end):
        if number == 1:
            key = bytes(buf[s:e]).decode("utf-8", "replace")
        elif number == 2:
            value = bytes(buf[s:e]).decode("utf-8", "replace")
    return key, value


class _Scanner:
    def __init__(self, buf: memoryview) -> None:
        self.buf = buf
        self.locations: list[str] = []

    def tensor(self, start: int, end: int) -> None:
        for number, s, e in _fields(self.buf, start, end):
            if number == 13:
                key, value = _entry(self.buf, s, e)
                if key == "location":
                    self.locations.append(value)

    def sparse_tensor(self, start: int, end: int) -> None:
        for number, s, e in _fields(self.buf, start, end):
            if number in (1, 2):
                self.tensor(s, e)

    def node(self, start: int, end: int, depth: int) -> None:
        for number, s, e in _fields(self.buf, start, end):
            if number == 5:
                self.attribute(s, e, depth)

    def attribute(self, start: int, end: int, depth: int) -> None:
        for number, s, e in _fields(self.buf, start, end):
            if number in (5, 10):
                self.tensor(s, e)
            elif number in (6, 11):
                self.graph(s, e, depth + 1)
            elif number in (22, 23):
                self.sparse_tensor(s, e)

    def graph(self, start: int, end: int, depth: int) -> None:
        if depth > MAX_DEPTH:
            raise _Malformed("subgraphs nested too deep")
        for number, s, e in _fields(self.buf, start, end):
            if number == 1:
                self.node(s, e, depth)
            elif number == 5:
                self.tensor(s, e)
            elif number == 15:
                self.sparse_tensor(s, e)

    def model(self) -> dict[str, str]:
        metadata = {}
        for number, s, e in _fields(self.buf, 0, len(self.buf)):
            if number == 7:
                self.graph(s, e, 0)
            elif number == 14:
                key, value = _entry(self.buf, s, e)
                metadata[key] = value
            elif number == 25:
                for inner, fs, fe in _fields(self.buf, s, e):
                    if inner == 7:
                        self.node(fs, fe, 0)
        return metadata


def scan_graph(path: str | Path) -> GraphScan:
    """Read ``path``'s external-data locations and metadata; a file that is not a ModelProto is a ContractError."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ContractError(f"{path}: cannot read the graph ({exc.strerror or exc})") from None
    scanner = _Scanner(memoryview(data))
    try:
        metadata = scanner.model()
    except _Malformed as exc:
        raise ContractError(f"{path}: not an ONNX model file ({exc})") from None
    return GraphScan(external_files=tuple(dict.fromkeys(scanner.locations)), metadata=metadata)
