"""A tiny ONNX model written as raw protobuf, so the onnx embedder is tested without the `onnx`
package or any download.

Graph: input (N, 3, H, W) float -> GlobalAveragePool -> "pooled" (N, 3, 1, 1) -> Flatten ->
"feat" (N, 3) -> MatMul W (3, K) -> "proj" (N, K) (the graph output). So on a uniform image the
features are known exactly: feat = (colour - mean) / std in the model's channel order.
"""

from __future__ import annotations

import numpy as np


def _varint(n: int) -> bytes:
    out = bytearray()
    n &= (1 << 64) - 1
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def _key(field: int, wire: int) -> bytes:
    return _varint((field << 3) | wire)


def _int(field: int, v: int) -> bytes:
    return _key(field, 0) + _varint(v)


def _bytes(field: int, data: bytes | str) -> bytes:
    if isinstance(data, str):
        data = data.encode()
    return _key(field, 2) + _varint(len(data)) + data


def _tensor(name: str, arr: np.ndarray) -> bytes:
    # TensorProto: dims=1, data_type=2 (FLOAT=1), name=8, raw_data=9
    arr = np.ascontiguousarray(arr, dtype="<f4")
    return b"".join(_int(1, d) for d in arr.shape) + _int(2, 1) + _bytes(8, name) + _bytes(9, arr.tobytes())


def _value_info(name: str, shape: list) -> bytes:
    # ValueInfoProto name=1 type=2; TypeProto tensor_type=1; Tensor elem_type=1 shape=2;
    # TensorShapeProto dim=1; Dimension dim_value=1 / dim_param=2
    dims = b"".join(_bytes(1, _int(1, d) if isinstance(d, int) else _bytes(2, d)) for d in shape)
    tensor_type = _int(1, 1) + _bytes(2, dims)
    return _bytes(1, name) + _bytes(2, _bytes(1, tensor_type))


def _node(op: str, inputs: list[str], outputs: list[str], name: str, attrs: bytes = b"") -> bytes:
    # NodeProto input=1 output=2 name=3 op_type=4 attribute=5
    return (b"".join(_bytes(1, i) for i in inputs) + b"".join(_bytes(2, o) for o in outputs)
            + _bytes(3, name) + _bytes(4, op) + attrs)


def _attr_int(name: str, v: int) -> bytes:
    # AttributeProto name=1 i=3 type=20 (INT=2)
    return _bytes(5, _bytes(1, name) + _int(3, v) + _int(20, 2))


def tiny_model(W: np.ndarray, size: tuple[int, int] = (8, 8), batch: int | str = "N", gap: bool = True) -> bytes:
    """Serialized ONNX ModelProto (opset 13) of the graph above; `W` is (3, K).

    With ``gap=False`` the pooling is skipped: "feat" is the whole flattened input (N, 3*H*W)
    and `W` is (3*H*W, K), so the output depends on where colours are (not mirror invariant).
    """
    h, w = size[1], size[0]
    k = int(W.shape[1])
    if gap:
        nodes = (_bytes(1, _node("GlobalAveragePool", ["input"], ["pooled"], "gap"))
                 + _bytes(1, _node("Flatten", ["pooled"], ["feat"], "flatten", _attr_int("axis", 1))))
    else:
        nodes = _bytes(1, _node("Flatten", ["input"], ["feat"], "flatten", _attr_int("axis", 1)))
    nodes += _bytes(1, _node("MatMul", ["feat", "W"], ["proj"], "matmul"))
    graph = (nodes + _bytes(2, "tiny") + _bytes(5, _tensor("W", W))
             + _bytes(11, _value_info("input", [batch, 3, h, w]))
             + _bytes(12, _value_info("proj", [batch, k])))
    opset = _bytes(1, "") + _int(2, 13)
    # ModelProto ir_version=1 producer_name=2 graph=7 opset_import=8
    return _int(1, 7) + _bytes(2, "facesynth-tests") + _bytes(7, graph) + _bytes(8, opset)


def write_tiny_model(path, W: np.ndarray, size=(8, 8), gap: bool = True) -> None:
    with open(path, "wb") as f:
        f.write(tiny_model(np.asarray(W, np.float32), size, gap=gap))

