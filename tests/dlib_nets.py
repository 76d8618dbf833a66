"""Test helpers for the dlib-network converter: a writer of dlib's serialization for tiny
networks (so the reader is tested on files with known contents) and a plain numpy forward
pass that follows dlib's layer semantics literally (the reference the ONNX graph must match).
"""

from __future__ import annotations

import numpy as np

# ------------------------------------------------------------------ dlib's serialization format


def d_int(v: int) -> bytes:
    mag = abs(int(v))
    body = mag.to_bytes(max(1, (mag.bit_length() + 7) // 8), "little")
    return bytes([len(body) | (0x80 if v < 0 else 0)]) + body


def d_float(v: float) -> bytes:
    m, e = np.frexp(np.float64(np.float32(v)))
    return d_int(int(m * 2 ** 24)) + d_int(int(e) - 24)


def d_str(s: str) -> bytes:
    return d_int(len(s)) + s.encode("latin-1")


def d_tensor(a=None) -> bytes:
    a = np.zeros((0, 0, 0, 0), np.float32) if a is None else np.asarray(a, np.float32)
    shape = (a.shape + (1, 1, 1, 1))[:4] if a.ndim < 4 else a.shape
    return d_int(2) + b"".join(d_int(d) for d in shape) + a.astype("<f4").tobytes()


def d_alias(*shape) -> bytes:
    return d_int(1) + b"".join(d_int(d) for d in shape)


MULTS = d_float(1.0) * 3 + d_float(0.0)


def con(w, b, stride, pad) -> bytes:
    f, c, kh, kw = w.shape
    return (d_str("con_4") + d_tensor(np.concatenate([w.ravel(), b]).reshape(-1, 1, 1, 1))
            + b"".join(d_int(v) for v in (f, kh, kw, stride, stride, pad, pad))
            + d_alias(f, c, kh, kw) + d_alias(1, f, 1, 1) + MULTS)


def affine(g, b) -> bytes:
    c = len(g)
    return (d_str("affine_") + d_tensor(np.concatenate([g, b]).reshape(-1, 1, 1, 1)) + d_alias(1, c, 1, 1)
            + d_alias(1, c, 1, 1) + d_int(0))


def bn_con(g, b, mean, var, eps=1e-4) -> bytes:
    c = len(g)
    return (d_str("bn_con2") + d_tensor(np.concatenate([g, b]).reshape(-1, 1, 1, 1)) + d_alias(1, c, 1, 1)
            + d_alias(1, c, 1, 1) + d_tensor() * 2 + d_tensor(np.reshape(mean, (1, c, 1, 1)))
            + d_tensor(np.reshape(var, (1, c, 1, 1))) + d_int(300) + d_int(1000) + MULTS + d_float(eps))


def pool(kind: str, k: int, s: int) -> bytes:
    return d_str(f"{kind}_pool_2") + b"".join(d_int(v) for v in (k, k, s, s, 0, 0))


def fc(w) -> bytes:
    n_in, n_out = w.shape
    return (d_str("fc_2") + d_int(n_out) + d_int(n_in) + d_tensor(w.reshape(n_in, n_out, 1, 1))
            + d_alias(n_in, n_out, 1, 1) + d_alias(0, 0, 0, 0) + d_int(1) + MULTS)


RELU, ADD_PREV, MARKER = d_str("relu_"), d_str("add_prev_"), None


def write_net(layers: list, mean=(122.782, 117.001, 104.298), size=(150, 150), loss="loss_metric_2") -> bytes:
    """dlib's bytes of ``loss<layers[-1]<...<layers[0]<input>>>``: `layers` bottom to top, each
    the details bytes of an add_layer or MARKER (a tag / skip layer)."""
    out = d_int(1) + d_str(loss) + d_float(0.04) + d_float(0.6)
    for det in reversed(layers[1:]):
        out += d_int(1 if det is MARKER else 2)
    out += d_int(3) + d_str("input_rgb_image_sized") + b"".join(d_float(m) for m in mean)
    out += d_int(size[0]) + d_int(size[1])
    out += layers[0] + b"110" + d_tensor() * 3 + d_int(1)
    for det in layers[1:]:
        if det is not MARKER:
            out += det + b"110" + d_tensor() * 3
    return out


# ------------------------------------------------------------------ dlib's semantics in numpy


def _conv(x, w, b, s, p):
    x = np.pad(x, ((0, 0), (0, 0), (p[0], p[0]), (p[1], p[1])))
    kh, kw = w.shape[2:]
    win = np.lib.stride_tricks.sliding_window_view(x, (kh, kw), axis=(2, 3))[:, :, ::s[0], ::s[1]]
    return np.einsum("nchwij,fcij->nfhw", win, w, optimize=True) + b[None, :, None, None]


def _pool(x, kind, k, s):
    if k == (0, 0):
        return x.max(axis=(2, 3), keepdims=True) if kind == "max_pool" else x.mean(axis=(2, 3), keepdims=True)
    win = np.lib.stride_tricks.sliding_window_view(x, k, axis=(2, 3))[:, :, ::s[0], ::s[1]]
    return win.max(axis=(4, 5)) if kind == "max_pool" else win.mean(axis=(4, 5))


def _add(a, b):
    shape = np.maximum(a.shape, b.shape)
    out = np.zeros(shape)
    out[:a.shape[0], :a.shape[1], :a.shape[2], :a.shape[3]] += a
    out[:b.shape[0], :b.shape[1], :b.shape[2], :b.shape[3]] += b
    return out


def reference_forward(net, spec, chips_rgb) -> list:
    """float64 output of every layer (index-aligned with net.layers) for (N, H, W, 3) RGB chips;
    `spec` names tags and skips as in dlib_resnet.FACE_RESNET."""
    mean = np.asarray(net.input["mean_rgb"], np.float64)
    x = (np.asarray(chips_rgb, np.float64) - mean).transpose(0, 3, 1, 2) * net.input["scale"]
    tags, outs = {}, []
    for sp, layer in zip(spec, net.layers):
        k, p, w = sp[0], layer.params, layer.weights
        if k == "tag":
            tags[sp[1]] = x
        elif k == "skip":
            x = tags[sp[1]]
        elif k == "con":
            assert p["padding"] == ((p["kernel"][0] // 2,) * 2 if p["stride"] == (1, 1) else (0, 0))
            x = _conv(x, w["filters"].astype(np.float64), w["bias"], p["stride"], p["padding"])
        elif k == "affine":
            x = x * w["gamma"][None, :, None, None] + w["beta"][None, :, None, None]
        elif k == "relu":
            x = np.maximum(x, 0)
        elif k in ("max_pool", "avg_pool"):
            x = _pool(x, k, p["window"], p["stride"])
        elif k == "add_prev":
            x = _add(x, tags[sp[1]])
        elif k == "fc":
            x = x.reshape(len(x), -1) @ w["weights"].astype(np.float64)
        outs.append(x)
    return outs
