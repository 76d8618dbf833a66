"""A minimal ONNX writer: protobuf encoding of a ModelProto by hand, no ``onnx`` package.

Only what a feed-forward CNN needs: float32 / int64 initializers (raw_data), nodes with int,
ints and float attributes, one input and one output with shapes (a string dimension is
symbolic, e.g. the batch). Field numbers are those of onnx/onnx.proto (IR version 7, opset 13).
"""

from __future__ import annotations

import numpy as np

IR_VERSION = 7
OPSET = 13
_FLOAT, _INT64 = 1, 7  # TensorProto.DataType
_ATTR_FLOAT, _ATTR_INT, _ATTR_INTS = 1, 2, 7  # AttributeProto.AttributeType


def _varint(n: int) -> bytes:
    n &= (1 << 64) - 1  # negative int64 values are written as 10-byte two's complement
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def _int(field: int, v: int) -> bytes:
    return _varint(field << 3) + _varint(v)


def _bytes(field: int, data: bytes | str) -> bytes:
    if isinstance(data, str):
        data = data.encode()
    return _varint((field << 3) | 2) + _varint(len(data)) + data


def _float(field: int, v: float) -> bytes:
    return _varint((field << 3) | 5) + np.float32(v).tobytes()


def tensor_proto(name: str, arr: np.ndarray) -> bytes:
    """TensorProto (dims=1, data_type=2, name=8, raw_data=9) of a float32 or int64 array."""
    arr = np.asarray(arr)
    if arr.dtype.kind in "iu":
        arr, dtype = np.ascontiguousarray(arr, "<i8"), _INT64
    else:
        arr, dtype = np.ascontiguousarray(arr, "<f4"), _FLOAT
    return (b"".join(_int(1, int(d)) for d in arr.shape) + _int(2, dtype) + _bytes(8, name)
            + _bytes(9, arr.tobytes()))


def value_info(name: str, shape: list) -> bytes:
    """ValueInfoProto of a float tensor; int dims are fixed, str dims symbolic."""
    dims = b"".join(_bytes(1, _int(1, d) if isinstance(d, int) else _bytes(2, d)) for d in shape)
    tensor_type = _int(1, _FLOAT) + _bytes(2, dims)
    return _bytes(1, name) + _bytes(2, _bytes(1, tensor_type))


def _attribute(name: str, v) -> bytes:
    # AttributeProto name=1 f=2 i=3 ints=8 type=20
    if isinstance(v, float):
        return _bytes(1, name) + _float(2, v) + _int(20, _ATTR_FLOAT)
    if isinstance(v, (list, tuple)):
        return _bytes(1, name) + b"".join(_int(8, int(x)) for x in v) + _int(20, _ATTR_INTS)
    return _bytes(1, name) + _int(3, int(v)) + _int(20, _ATTR_INT)


class Graph:
    """Accumulates nodes and initializers; `model` serializes the whole ModelProto."""

    def __init__(self, name: str):
        self.name = name
        self.nodes: list[bytes] = []
        self.inits: list[bytes] = []
        self._names: set[str] = set()

    def const(self, name: str, arr: np.ndarray) -> str:
        """Add an initializer; returns its name."""
        self._claim(name)
        self.inits.append(tensor_proto(name, arr))
        return name

    def node(self, op: str, inputs: list[str], output: str, **attrs) -> str:
        """Add a node with one output (named `output`); returns the output's name."""
        self._claim(output)
        # NodeProto input=1 output=2 name=3 op_type=4 attribute=5
        body = (b"".join(_bytes(1, i) for i in inputs) + _bytes(2, output) + _bytes(3, output)
                + _bytes(4, op) + b"".join(_bytes(5, _attribute(k, v)) for k, v in attrs.items()))
        self.nodes.append(body)
        return output

    def _claim(self, name: str) -> None:
        if name in self._names:
            raise ValueError(f"duplicate tensor name {name!r} in graph {self.name}")
        self._names.add(name)

    def model(self, inp: tuple[str, list], outputs: list[tuple[str, list]], producer: str = "facesynth",
              doc: str = "") -> bytes:
        """Serialized ModelProto (ir_version=1 producer_name=2 doc_string=6 graph=7 opset_import=8)
        with one input and the given outputs, each (name, shape)."""
        # GraphProto node=1 name=2 initializer=5 doc_string=10 input=11 output=12
        graph = (b"".join(_bytes(1, n) for n in self.nodes) + _bytes(2, self.name)
                 + b"".join(_bytes(5, t) for t in self.inits)
                 + _bytes(11, value_info(*inp)) + b"".join(_bytes(12, value_info(*o)) for o in outputs))
        opset = _bytes(1, "") + _int(2, OPSET)
        return (_int(1, IR_VERSION) + _bytes(2, producer) + (_bytes(6, doc) if doc else b"")
                + _bytes(7, graph) + _bytes(8, opset))
