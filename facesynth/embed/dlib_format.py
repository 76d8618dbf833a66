"""Reader of dlib's binary serialization of a DNN (``dlib::serialize(net, file)``), numpy out.

What dlib writes (dlib/serialize.h, dlib/dnn/{core,tensor,layers,input,loss}.h):

- integer: a control byte (bit 7: negative; bits 0-3: how many bytes follow), then the absolute
  value little-endian in that many bytes.
- float / double: two integers, mantissa then exponent (value = mantissa * 2**exponent);
  exponents 32000 / 32001 / 32002 stand for +inf / -inf / nan.
- bool: the ASCII byte ``1`` or ``0``. string: an integer length, then the bytes.
- tensor: version 2, then num_samples, k, nr, nc, then every value as little-endian float32.
  alias_tensor (a view's shape): version 1, num_samples, k, nr, nc.
- the network, outermost first: ``add_loss_layer`` (version 1, loss details, subnet);
  ``add_layer`` (version 2: subnet, layer details, three bools, three tensors);
  ``add_layer`` over the input layer (version 2 or 3: input layer, layer details, three bools,
  three tensors, and with version 3 the sample expansion factor); ``add_tag_layer`` and
  ``add_skip_layer`` (version 1, subnet: nothing else, so the file does not say which of the
  two a marker is nor its tag number). Layer and loss details begin with a version string that
  names their type (``con_4``, ``affine_``, ``loss_metric_2`` ...).

`read_dlib_net` turns a file into a `DlibNet`: the loss, the input layer and the layers bottom
(input side) to top with their hyper-parameters and float32 weights, tags and skips as
``marker`` entries. Anything outside the subset below is refused with `DlibFormatError` naming
the byte offset and what was found.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import FacesynthError

INF_EXPONENTS = {32000: np.inf, 32001: -np.inf, 32002: np.nan}


class DlibFormatError(FacesynthError):
    """The file is not a dlib DNN this reader understands (names the file, offset and reason)."""


@dataclass
class Layer:
    """One layer of a dlib network.

    kind: ``con``, ``affine``, ``relu``, ``max_pool``, ``avg_pool``, ``add_prev``, ``fc`` or
    ``marker`` (a tag or skip layer). params: hyper-parameters (ints). weights: float32 arrays,
    con: ``filters`` (F, C, kh, kw) and ``bias`` (F,); affine: ``gamma``, ``beta`` (C,); fc:
    ``weights`` (inputs, outputs) and ``bias`` (outputs,) or None. offset: byte offset of its
    details in the file (for messages).
    """

    kind: str
    params: dict = field(default_factory=dict)
    weights: dict = field(default_factory=dict)
    offset: int = 0

    def describe(self) -> str:
        args = ", ".join(f"{k}={v}" for k, v in self.params.items())
        return f"{self.kind}({args})" if args else self.kind


@dataclass
class DlibNet:
    """A parsed network: ``loss`` and ``input`` dicts, ``layers`` bottom to top."""

    loss: dict
    input: dict
    layers: list


class _Stream:
    """Cursor over the file's bytes with dlib's primitive decoders."""

    def __init__(self, data: bytes, name: str):
        self.data = memoryview(data)
        self.pos = 0
        self.name = name

    def fail(self, what: str, at: int | None = None) -> DlibFormatError:
        return DlibFormatError(f"{self.name}: at byte {self.pos if at is None else at}: {what} "
                               "(not a dlib DNN file this converter understands)")

    def _take(self, n: int) -> memoryview:
        if self.pos + n > len(self.data):
            raise self.fail(f"file ends inside a value (needs {n} more bytes)")
        out = self.data[self.pos:self.pos + n]
        self.pos += n
        return out

    def int(self) -> int:
        ctrl = self._take(1)[0]
        n = ctrl & 0x0F
        if n > 8 or ctrl & 0x70:
            raise self.fail(f"bad integer control byte 0x{ctrl:02x}", self.pos - 1)
        v = int.from_bytes(self._take(n), "little")
        return -v if ctrl & 0x80 else v

    def float(self) -> float:
        mantissa, exponent = self.int(), self.int()
        if exponent in INF_EXPONENTS:
            return float(INF_EXPONENTS[exponent])
        return float(np.ldexp(float(mantissa), exponent))

    def bool(self) -> bool:
        c = bytes(self._take(1))
        if c not in (b"0", b"1"):
            raise self.fail(f"expected a bool ('0' or '1'), found {c!r}", self.pos - 1)
        return c == b"1"

    def string(self, limit: int = 4096) -> str:
        n = self.int()
        if not 0 <= n <= limit:
            raise self.fail(f"expected a short string, found length {n}")
        return bytes(self._take(n)).decode("latin-1")

    def peek_string(self) -> str | None:
        """The string at the cursor if one plausibly starts there (cursor unchanged)."""
        pos = self.pos
        try:
            s = self.string(limit=64)
        except DlibFormatError:
            s = None
        self.pos = pos
        return s if s and s.isprintable() else None

    def version(self, what: str, allowed: tuple[int, ...]) -> int:
        at = self.pos
        v = self.int()
        if v not in allowed:
            raise self.fail(f"{what}: version {v}, expected {' or '.join(map(str, allowed))}", at)
        return v

    def tensor(self) -> np.ndarray:
        """(num_samples, k, nr, nc) float32."""
        self.version("tensor", (2,))
        shape = tuple(self.int() for _ in range(4))
        if any(d < 0 for d in shape):
            raise self.fail(f"negative tensor shape {shape}")
        n = int(np.prod(shape, dtype=np.int64))
        return np.frombuffer(self._take(4 * n), "<f4").astype(np.float32).reshape(shape)

    def alias(self) -> tuple[int, int, int, int]:
        self.version("alias_tensor", (1,))
        return tuple(self.int() for _ in range(4))


# --------------------------------------------------------------------------------------------
# layer details


def _multipliers(s: _Stream, n: int) -> None:
    for _ in range(n):  # learning-rate and weight-decay multipliers: training only
        s.float()


def _con(s: _Stream, at: int) -> Layer:
    params = s.tensor().ravel()
    f, kh, kw, sy, sx, py, px = (s.int() for _ in range(7))
    filt, bias = s.alias(), s.alias()
    _multipliers(s, 4)
    if filt[0] != f or filt[2:] != (kh, kw) or bias[1] != f or params.size != np.prod(filt) + f:
        raise s.fail(f"con_4: inconsistent shapes (filters {filt}, bias {bias}, {params.size} values)", at)
    w = params[:np.prod(filt)].reshape(filt)
    return Layer("con", {"filters": f, "kernel": (kh, kw), "stride": (sy, sx), "padding": (py, px)},
                 {"filters": w, "bias": params[w.size:].copy()}, at)


def _affine(s: _Stream, at: int) -> Layer:
    params = s.tensor().ravel()
    gamma, beta = s.alias(), s.alias()
    mode = s.int()
    c = int(np.prod(gamma))
    if mode != 0 or gamma != beta or params.size != 2 * c:
        raise s.fail(f"affine_: only the per-channel (conv) mode is supported, found mode {mode}, "
                     f"gamma {gamma}, {params.size} values", at)
    return Layer("affine", {"channels": c}, {"gamma": params[:c].copy(), "beta": params[c:].copy()}, at)


def _bn_con(s: _Stream, at: int) -> Layer:
    """A batch-norm layer read as the affine layer dlib makes of it at inference."""
    params = s.tensor().ravel()
    gamma = s.alias()
    s.alias()  # beta: the same shape
    s.tensor(), s.tensor()  # batch means / inverse stds of the last training batch
    mean, var = s.tensor().ravel(), s.tensor().ravel()
    s.int(), s.int()  # num_updates, running_stats_window_size
    _multipliers(s, 4)
    eps = s.float()
    c = int(np.prod(gamma))
    if params.size != 2 * c or mean.size != c or var.size != c:
        raise s.fail(f"bn_con2: inconsistent shapes (gamma {gamma}, {params.size} values)", at)
    g = params[:c].astype(np.float64) / np.sqrt(var.astype(np.float64) + eps)
    b = params[c:] - g * mean
    return Layer("affine", {"channels": c}, {"gamma": g.astype(np.float32), "beta": b.astype(np.float32)}, at)


def _pool(kind: str):
    def read(s: _Stream, at: int) -> Layer:
        kh, kw, sy, sx, py, px = (s.int() for _ in range(6))
        return Layer(kind, {"window": (kh, kw), "stride": (sy, sx), "padding": (py, px)}, {}, at)
    return read


def _fc(s: _Stream, at: int) -> Layer:
    n_out, n_in = s.int(), s.int()
    params = s.tensor()
    weights, biases = s.alias(), s.alias()
    mode = s.int()
    _multipliers(s, 4)
    has_bias = mode == 0
    if mode not in (0, 1) or weights[:2] != (n_in, n_out) or params.size != (n_in + has_bias) * n_out:
        raise s.fail(f"fc_2: inconsistent shapes (weights {weights}, bias {biases}, mode {mode})", at)
    p = params.reshape(n_in + has_bias, n_out)
    return Layer("fc", {"outputs": n_out, "bias": has_bias},
                 {"weights": p[:n_in].copy(), "bias": p[n_in].copy() if has_bias else None}, at)


LAYERS = {
    "con_4": _con,
    "affine_": _affine,
    "bn_con2": _bn_con,
    "relu_": lambda s, at: Layer("relu", {}, {}, at),
    "add_prev_": lambda s, at: Layer("add_prev", {}, {}, at),
    "max_pool_2": _pool("max_pool"),
    "avg_pool_2": _pool("avg_pool"),
    "fc_2": _fc,
}


def _details(s: _Stream) -> Layer:
    at = s.pos
    name = s.string()
    if name not in LAYERS:
        raise s.fail(f"unsupported layer type {name!r} (supported: {', '.join(LAYERS)})", at)
    return LAYERS[name](s, at)


def _input(s: _Stream) -> dict:
    at = s.pos
    name = s.string()
    if name != "input_rgb_image_sized":
        raise s.fail(f"unsupported input layer {name!r} (supported: input_rgb_image_sized)", at)
    mean = (s.float(), s.float(), s.float())
    size = (s.int(), s.int())
    return {"type": "rgb_image_sized", "mean_rgb": mean, "scale": 1.0 / 256.0, "size": size}


def _loss(s: _Stream) -> dict:
    at = s.pos
    name = s.string()
    if name != "loss_metric_2":
        raise s.fail(f"unsupported loss layer {name!r} (supported: loss_metric_2)", at)
    return {"type": "metric", "margin": s.float(), "distance_threshold": s.float()}


def _tail(s: _Stream, over_input: bool, version: int) -> None:
    """What add_layer writes after the details: state flags and training buffers."""
    for _ in range(3):
        s.bool()
    for _ in range(3):
        s.tensor()
    if over_input and version == 3:
        s.int()  # sample expansion factor


def parse_dlib_net(data: bytes, name: str = "<bytes>") -> DlibNet:
    """Parse a whole serialized network (see the module docstring); must end at the last byte."""
    s = _Stream(data, name)
    if not data:
        raise s.fail("empty file")
    s.version("add_loss_layer", (1,))
    loss = _loss(s)
    wrappers: list[tuple[str, int]] = []  # outermost first: ("layer", version) / ("marker", 1)
    while True:
        at = s.pos
        v = s.version("network layer", (1, 2, 3))
        if v in (2, 3) and (s.peek_string() or "").startswith("input"):
            wrappers.append(("input", v))
            break
        if v == 3:
            raise s.fail("add_layer version 3 is only written over the input layer", at)
        wrappers.append(("layer", v) if v == 2 else ("marker", v))
        if len(wrappers) > 100_000:
            raise s.fail("no input layer found")
    inp = _input(s)
    bottom = _details(s)
    _tail(s, True, wrappers[-1][1])
    layers = [bottom]
    for kind, v in reversed(wrappers[:-1]):
        if kind == "marker":
            layers.append(Layer("marker", {}, {}, s.pos))
            continue
        layers.append(_details(s))
        _tail(s, False, v)
    if s.pos != len(data):
        raise s.fail(f"{len(data) - s.pos} unread bytes after the network")
    return DlibNet(loss, inp, layers)


def read_dlib_net(path: str | Path) -> DlibNet:
    """`parse_dlib_net` of a file."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise DlibFormatError(f"{path}: cannot read ({e})") from None
    return parse_dlib_net(data, str(path))
