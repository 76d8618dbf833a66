"""A tiny ONNX model built with facesynth's own protobuf writer (`facesynth.embed.onnx_proto`),
so the onnx embedder is tested without the `onnx` package or any download.

Graph: input (N, 3, H, W) float -> GlobalAveragePool -> "pooled" (N, 3, 1, 1) -> Flatten ->
"feat" (N, 3) -> MatMul W (3, K) -> "proj" (N, K) (the graph output). So on a uniform image the
features are known exactly: feat = (colour - mean) / std in the model's channel order.
"""

from __future__ import annotations

import numpy as np

from facesynth.embed.onnx_proto import Graph


def tiny_model(W: np.ndarray, size: tuple[int, int] = (8, 8), batch: int | str = "N", gap: bool = True) -> bytes:
    """Serialized ONNX ModelProto (opset 13) of the graph above; `W` is (3, K).

    With ``gap=False`` the pooling is skipped: "feat" is the whole flattened input (N, 3*H*W)
    and `W` is (3*H*W, K), so the output depends on where colours are (not mirror invariant).
    """
    h, w = size[1], size[0]
    g = Graph("tiny")
    x = g.node("GlobalAveragePool", ["input"], "pooled") if gap else "input"
    feat = g.node("Flatten", [x], "feat", axis=1)
    g.node("MatMul", [feat, g.const("W", np.asarray(W, np.float32))], "proj")
    return g.model(("input", [batch, 3, h, w]), [("proj", [batch, int(W.shape[1])])], producer="facesynth-tests")


def write_tiny_model(path, W: np.ndarray, size=(8, 8), gap: bool = True) -> None:
    with open(path, "wb") as f:
        f.write(tiny_model(np.asarray(W, np.float32), size, gap=gap))
