"""dlib's face-recognition ResNet as an ONNX graph, built from the weights of its own file.

The architecture is that of dlib's ``dnn_face_recognition_ex.cpp`` (``anet_type``), written here
bottom (input) to top as dlib's templates expand:

    input_rgb_image_sized<150> -> con<32,7,7,2,2> affine relu max_pool<3,3,2,2>
    -> 3 x ares<32> -> ares_down<64> 3 x ares<64> -> ares_down<128> 2 x ares<128>
    -> ares_down<256> 2 x ares<256> -> ares_down<256> -> avg_pool_everything -> fc_no_bias<128>

    ares<N>      = tag1, con<N,3,3,1,1> affine relu con<N,3,3,1,1> affine, add_prev1, relu
    ares_down<N> = tag1, con<N,3,3,2,2> affine relu con<N,3,3,1,1> affine, tag2, skip1,
                   avg_pool<2,2,2,2>, add_prev2, relu

dlib's file does not record which marker is a tag and which a skip (nor tag numbers), so the
file's layer sequence is matched against this list (types, filters, kernels, strides); a file of
another layout is refused with the first difference. The weights, paddings and input
normalisation always come from the file.

Semantics carried over from dlib (dlib/dnn/layers.h, input.h, cpu_dlib.cpp):
- input: planes R, G, B of ``(pixel - mean_rgb) / 256`` (the means are stored in the file);
- con: cross-correlation with zero padding as stored (dlib's default: k/2 for stride 1, 0 for
  strided ones), output size ``1 + (n + 2p - k) // s``; affine: ``gamma * x + beta`` per
  channel (folded into the convolution before it; bn layers were made affine by the reader);
- max_pool / avg_pool: the same size rule; a window of 0 pools the whole plane;
- add_prev: the sum of two tensors of possibly different shapes is as large as the larger in
  every dimension, each zero-padded at the end (the strided branch of a downsampling block is a
  row and column short of its pooled shortcut at 8x8 and 4x4, and the shortcut has half the
  channels at the first block of a level);
- fc_no_bias: ``x (N, inputs) @ W (inputs, outputs)``; loss_metric outputs that vector as is.
"""

from __future__ import annotations

import numpy as np

from .dlib_format import DlibFormatError, DlibNet, Layer
from .onnx_proto import Graph

INPUT, OUTPUT = "rgb", "descriptor"


def _block(n: int, stride: int) -> list[tuple]:
    return [("con", n, 3, stride), ("affine",), ("relu",), ("con", n, 3, 1), ("affine",)]


def _ares(n: int) -> list[tuple]:
    return [("tag", 1), *_block(n, 1), ("add_prev", 1), ("relu",)]


def _ares_down(n: int) -> list[tuple]:
    return [("tag", 1), *_block(n, 2), ("tag", 2), ("skip", 1), ("avg_pool", 2, 2), ("add_prev", 2), ("relu",)]


FACE_RESNET: list[tuple] = [
    ("con", 32, 7, 2), ("affine",), ("relu",), ("max_pool", 3, 2),
    *_ares(32) * 3,
    *_ares_down(64), *_ares(64) * 3,
    *_ares_down(128), *_ares(128) * 2,
    *_ares_down(256), *_ares(256) * 2,
    *_ares_down(256),
    ("avg_pool", 0, 1), ("fc", 128),
]


def _matches(spec: tuple, layer: Layer) -> bool:
    kind, p = spec[0], layer.params
    if kind in ("tag", "skip"):
        return layer.kind == "marker"
    if kind != layer.kind:
        return False
    if kind == "con":
        return p["filters"] == spec[1] and p["kernel"] == (spec[2],) * 2 and p["stride"] == (spec[3],) * 2
    if kind in ("max_pool", "avg_pool"):
        return p["window"] == (spec[1],) * 2 and p["stride"] == (spec[2],) * 2
    if kind == "fc":
        return p["outputs"] == spec[1] and not p["bias"]
    return True


def match_face_resnet(net: DlibNet, name: str = "model") -> list[tuple[tuple, Layer]]:
    """Pair each entry of `FACE_RESNET` with the file's layer; DlibFormatError at the first
    difference (or on another loss / input)."""
    if net.loss.get("type") != "metric" or net.input.get("type") != "rgb_image_sized":
        raise DlibFormatError(f"{name}: expected a loss_metric network on input_rgb_image_sized, found "
                              f"{net.loss.get('type')} on {net.input.get('type')}")
    for i, (spec, layer) in enumerate(zip(FACE_RESNET, net.layers)):
        if not _matches(spec, layer):
            raise DlibFormatError(f"{name}: layer {i} (byte {layer.offset}) is {layer.describe()}, but dlib's "
                                  f"face-recognition ResNet has {spec} there: not the dlib_face_recognition_resnet_"
                                  "model_v1 layout")
    if len(net.layers) != len(FACE_RESNET):
        raise DlibFormatError(f"{name}: {len(net.layers)} layers, dlib's face-recognition ResNet has "
                              f"{len(FACE_RESNET)}")
    return list(zip(FACE_RESNET, net.layers))


def _out_size(n: int, k: int, s: int, p: int) -> int:
    return 1 + (n + 2 * p - k) // s


class _Builder:
    """Walks the matched layers bottom to top, tracking each tensor's (C, H, W)."""

    def __init__(self, net: DlibNet):
        self.g = Graph("dlib_face_recognition_resnet")
        self.net = net
        self.shape: dict[str, tuple[int, int, int]] = {}
        self.tags: dict[int, str] = {}

    def pad_to(self, x: str, target: tuple[int, int, int], tag: str) -> str:
        c, h, w = self.shape[x]
        if (c, h, w) == target:
            return x
        pads = np.array([0, 0, 0, 0, 0, target[0] - c, target[1] - h, target[2] - w], np.int64)
        y = self.g.node("Pad", [x, self.g.const(f"{tag}_pads", pads)], f"{tag}_padded")  # constant zeros
        self.shape[y] = target
        return y

    def conv(self, x: str, layer: Layer, affine: Layer | None, first: bool, tag: str) -> str:
        w = layer.weights["filters"].astype(np.float64)
        b = layer.weights["bias"].astype(np.float64)
        (kh, kw), (sy, sx), (py, px) = layer.params["kernel"], layer.params["stride"], layer.params["padding"]
        if first and (py, px) == (0, 0):  # fold the input normalisation (exact without padding)
            mean = np.asarray(self.net.input["mean_rgb"], np.float64)
            scale = self.net.input["scale"]
            b = b - (w * mean[None, :, None, None]).sum(axis=(1, 2, 3)) * scale
            w = w * scale
        elif first:  # zero padding applies to the normalised input: normalise in the graph
            mean = np.asarray(self.net.input["mean_rgb"], np.float32).reshape(1, 3, 1, 1)
            x = self.g.node("Sub", [x, self.g.const("input_mean", mean)], "input_centred")
            x = self.g.node("Mul", [x, self.g.const("input_scale", np.float32([self.net.input["scale"]]))],
                            "input_normalised")
            self.shape[x] = self.shape[INPUT]
        if affine is not None:
            g, beta = affine.weights["gamma"].astype(np.float64), affine.weights["beta"].astype(np.float64)
            w, b = w * g[:, None, None, None], b * g + beta
        y = self.g.node("Conv", [x, self.g.const(f"{tag}_w", w), self.g.const(f"{tag}_b", b)], tag,
                        kernel_shape=[kh, kw], strides=[sy, sx], pads=[py, px, py, px])
        c, h, wd = self.shape[x]
        self.shape[y] = (layer.params["filters"], _out_size(h, kh, sy, py), _out_size(wd, kw, sx, px))
        return y

    def pool(self, x: str, layer: Layer, tag: str) -> str:
        c, h, w = self.shape[x]
        (kh, kw), (sy, sx), (py, px) = layer.params["window"], layer.params["stride"], layer.params["padding"]
        if kh == 0 and kw == 0:
            y = self.g.node("GlobalMaxPool" if layer.kind == "max_pool" else "GlobalAveragePool", [x], tag)
            self.shape[y] = (c, 1, 1)
            return y
        op = "MaxPool" if layer.kind == "max_pool" else "AveragePool"
        y = self.g.node(op, [x], tag, kernel_shape=[kh, kw], strides=[sy, sx], pads=[py, px, py, px])
        self.shape[y] = (c, _out_size(h, kh, sy, py), _out_size(w, kw, sx, px))
        return y

    def build(self, matched: list[tuple[tuple, Layer]], probes: bool = False) -> bytes:
        """The ModelProto; with `probes` every layer's output is a graph output too, named
        ``Lnnn_<kind>`` after its layer index (a convolution folded with its affine: the affine's)."""
        nr, nc = self.net.input["size"]
        x = INPUT
        self.shape[x] = (3, nr, nc)
        produced: list[str] = []  # tensors made by a layer, in order
        i = 0
        while i < len(matched):
            (spec, layer), kind = matched[i], matched[i][0][0]
            if kind == "con" and i + 1 < len(matched) and matched[i + 1][1].kind == "affine":
                i += 1  # fold the affine after it: the tensor is the affine layer's output
                x = self.conv(x, layer, matched[i][1], first=(x == INPUT), tag=f"L{i:03d}_affine")
            else:
                x = self.layer(x, spec, layer, f"L{i:03d}_{kind}")
            if kind not in ("tag", "skip"):
                produced.append(x)
            i += 1
        if matched[-1][0][0] != "fc":
            raise DlibFormatError("the network does not end in its fc layer")
        out_dim = matched[-1][1].params["outputs"]
        extra = [(t, ["N", *self.shape[t]]) for t in produced[:-1]] if probes else []
        return self.g.model((INPUT, ["N", 3, nr, nc]), [(x, ["N", out_dim]), *extra],
                            doc="dlib_face_recognition_resnet_model_v1 converted by facesynth")

    def layer(self, x: str, spec: tuple, layer: Layer, tag: str) -> str:
        """Add one (non-folded) layer on top of tensor `x`; returns its output tensor."""
        kind = spec[0]
        if kind == "tag":
            self.tags[spec[1]] = x
            return x
        if kind == "skip":
            return self.tags[spec[1]]
        if kind == "con":
            return self.conv(x, layer, None, first=(x == INPUT), tag=tag)
        if kind in ("max_pool", "avg_pool"):
            return self.pool(x, layer, tag)
        if kind == "fc":
            flat = self.g.node("Flatten", [x], f"{tag}_flat", axis=1)
            y = self.g.node("MatMul", [flat, self.g.const(f"{tag}_w", layer.weights["weights"])], OUTPUT)
            self.shape[y] = (layer.params["outputs"],)
            return y
        if kind == "affine":  # an affine not after a convolution: Mul + Add
            c = layer.params["channels"]
            gm = self.g.const(f"{tag}_g", layer.weights["gamma"].reshape(1, c, 1, 1))
            bt = self.g.const(f"{tag}_b", layer.weights["beta"].reshape(1, c, 1, 1))
            y = self.g.node("Add", [self.g.node("Mul", [x, gm], f"{tag}_mul"), bt], tag)
        elif kind == "relu":
            y = self.g.node("Relu", [x], tag)
        elif kind == "add_prev":
            other = self.tags[spec[1]]
            target = tuple(max(a, b) for a, b in zip(self.shape[x], self.shape[other]))
            y = self.g.node("Add", [self.pad_to(x, target, f"{tag}_a"), self.pad_to(other, target, f"{tag}_b")], tag)
            self.shape[y] = target
            return y
        else:
            raise DlibFormatError(f"no ONNX form for layer {spec}")
        self.shape[y] = self.shape[x]
        return y


def face_resnet_onnx(net: DlibNet, name: str = "model", probes: bool = False) -> bytes:
    """ONNX model bytes: input ``rgb`` (N, 3, 150, 150) float32 RGB in 0-255 -> ``descriptor``
    (N, 128), equal to dlib's ``compute_face_descriptor`` of the same chips. `probes` also
    exposes every layer's output (for per-layer tests)."""
    return _Builder(net).build(match_face_resnet(net, name), probes)
