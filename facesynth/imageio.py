"""Robust image reading and encoding shared by every stage.

Every stage reads inputs through `read_image` (or `read_image_scaled`), so grayscale, RGBA,
16-bit, CMYK JPEG and EXIF-rotated inputs come out the same way: uint8 BGR (H, W, 3), and bad
files raise `ItemError` with a reason code instead of crashing a worker. Only regular files are
read, their byte size is checked before they are read and their pixel count (from the header,
for every format OpenCV decodes) before they are decoded.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass

import cv2
import numpy as np

from .config import Field, settings_class
from .errors import ItemError
from .io import DEFAULT_MAX_BYTES, read_regular_file

DEFAULT_MAX_PIXELS = 100_000_000  # refuse decompression bombs (e.g. a 30000x30000 PNG)
# Decode larger photos at 1/2, 1/4 or 1/8 size: a face never needs more, and every copy a stage
# makes of a 99 MP photo costs 300 MB
DEFAULT_MAX_DECODE_PIXELS = 16_000_000

# The ``image`` section of every stage that decodes images (one source for these defaults).
IMAGE_SCHEMA = {
    "image": {
        "max_pixels": Field(DEFAULT_MAX_PIXELS, int, "refuse images with more pixels than this (decompression "
                            "bombs) as too_large; checked from the header before decoding",
                            check=lambda v: None if v >= 1 else "must be >= 1"),
        "max_bytes": Field(DEFAULT_MAX_BYTES, int, "refuse image files larger than this many bytes as too_large, "
                           "before reading them", check=lambda v: None if v >= 1 else "must be >= 1"),
        "max_decode_pixels": Field(DEFAULT_MAX_DECODE_PIXELS, int, "decode larger images at 1/2, 1/4 or 1/8 size "
                                   "(coordinates stay those of the full image); bounds memory per worker",
                                   check=lambda v: None if v >= 1 << 16 else "must be >= 65536"),
    },
}
ImageSettings = settings_class("image", IMAGE_SCHEMA["image"])


_RADIANCE_SIZE = re.compile(rb"([-+])([XY]) (\d+) ([-+])([XY]) (\d+)")


def _netpbm_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) of a PAM (P7) or PFM (PF/Pf) header, which Pillow does not parse."""
    if data[:2] == b"P7":
        head = data[:4096].split(b"ENDHDR", 1)[0]
        w = re.search(rb"\bWIDTH\s+(\d+)", head)
        h = re.search(rb"\bHEIGHT\s+(\d+)", head)
        return (int(w.group(1)), int(h.group(1))) if w and h else None
    if data[:2] in (b"PF", b"Pf"):
        m = re.match(rb"P[Ff]\s+(\d+)\s+(\d+)", data[:256])
        return (int(m.group(1)), int(m.group(2))) if m else None
    return None


def _radiance_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) of a Radiance HDR header (``#?RADIANCE`` ... blank line, ``-Y h +X w``)."""
    if not (data.startswith(b"#?RADIANCE") or data.startswith(b"#?RGBE")):
        return None
    end = data.find(b"\n\n", 0, 65536)
    if end < 0:
        return None
    m = _RADIANCE_SIZE.match(data[end + 2:end + 2 + 64])
    if not m:
        return None
    first, second = (m.group(2), int(m.group(3))), (m.group(5), int(m.group(6)))
    dims = dict([first, second])
    return (dims.get(b"X", 0), dims.get(b"Y", 0))



def _header(data: bytes) -> tuple[tuple[int, int] | None, bool, int]:
    """((width, height) as stored, or None if unknown; has an alpha channel; EXIF orientation
    1-8) from the file header, without decoding the pixels."""
    size = _netpbm_size(data) or _radiance_size(data)
    if size is not None:
        return size, False, 1
    import io

    from PIL import Image

    Image.MAX_IMAGE_PIXELS = None  # we apply our own limit in decode_image
    try:
        with Image.open(io.BytesIO(data)) as im:
            size = im.size
            try:
                alpha = im.mode in ("RGBA", "LA", "PA") or (im.mode == "P" and "transparency" in im.info)
                orientation = int(im.getexif().get(0x0112, 1) or 1)
            except Exception:
                alpha, orientation = False, 1
            return size, alpha, orientation
    except Exception:
        return None, False, 1


def image_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from the file header without decoding the pixels; None if unknown."""
    return _header(data)[0]


def _apply_orientation(img: np.ndarray, orientation: int) -> np.ndarray:
    """Rotate/flip as EXIF orientation says (OpenCV does this itself only for IMREAD_COLOR)."""
    ops = {2: [1], 3: [-1], 4: [0], 5: ["T"], 6: ["T", 1], 7: ["T", -1], 8: ["T", 0]}
    for op in ops.get(orientation, []):
        img = np.ascontiguousarray(np.swapaxes(img, 0, 1)) if op == "T" else cv2.flip(img, op)
    return img


@dataclass(frozen=True)
class DecodedImage:
    """An image as decoded, maybe reduced.

    Attributes:
        image: uint8 BGR (h, w, 3).
        size: (width, height) of the full image (EXIF orientation applied).
        scale: (sx, sy), decoded pixels per full-image pixel along x and y (1.0: full size).
            Pixel centres map as ``x_decoded + 0.5 = (x_full + 0.5) * sx`` (`to_decoded`).
    """

    image: np.ndarray
    size: tuple[int, int]
    scale: tuple[float, float] = (1.0, 1.0)

    @property
    def reduced(self) -> bool:
        return self.scale != (1.0, 1.0)

    def to_decoded(self, points: np.ndarray) -> np.ndarray:
        """float32 (N, 2) full-image pixel coordinates -> decoded-image ones."""
        s = np.asarray(self.scale, np.float64)
        return ((np.asarray(points, np.float64) + 0.5) * s - 0.5).astype(np.float32)

    def to_full(self, points: np.ndarray) -> np.ndarray:
        """float32 (N, 2) decoded-image pixel coordinates -> full-image ones."""
        s = np.asarray(self.scale, np.float64)
        return ((np.asarray(points, np.float64) + 0.5) / s - 0.5).astype(np.float32)

    def box_to_decoded(self, box) -> np.ndarray:
        """float32 (4,) box (x, y, w, h) of full-image pixels -> of decoded-image pixels."""
        b = np.asarray(box, np.float64)
        return np.concatenate([self.to_decoded(b[None, :2])[0], b[2:] * self.scale]).astype(np.float32)

    def box_to_full(self, box) -> np.ndarray:
        """float32 (4,) box (x, y, w, h) of decoded-image pixels -> of full-image pixels."""
        b = np.asarray(box, np.float64)
        return np.concatenate([self.to_full(b[None, :2])[0], b[2:] / np.asarray(self.scale)]).astype(np.float32)


def _reduction(pixels: int, max_decode_pixels: int | None) -> int:
    """The power-of-two size divisor k (1, 2, 4, 8, ...) with pixels / k^2 <= max_decode_pixels."""
    k = 1
    while max_decode_pixels and pixels > max_decode_pixels * k * k:
        k *= 2
    return k


def decode_image_scaled(data: bytes, name: str = "<bytes>", max_pixels: int = DEFAULT_MAX_PIXELS,
                        max_decode_pixels: int | None = DEFAULT_MAX_DECODE_PIXELS) -> DecodedImage:
    """Decode encoded image bytes to uint8 BGR, honouring EXIF orientation, reduced by a power
    of two when the image has more than `max_decode_pixels` pixels (None: never).

    JPEGs are reduced while decoding (libjpeg's 1/2, 1/4, 1/8 DCT scaling: the full image is
    never in memory); other formats are decoded whole, then shrunk (INTER_AREA). Alpha is
    composited over white; 16-bit is scaled to 8-bit; gray is replicated.
    Raises ItemError ``empty_file``, ``too_large`` or ``unreadable_image`` (also for a format
    whose header does not say its size: it could not be checked against `max_pixels`).
    """
    if len(data) == 0:
        raise ItemError("empty_file", f"{name}: file is empty (0 bytes)")
    size, alpha, orientation = _header(data)
    if size is None:
        raise ItemError("unreadable_image", f"{name}: not an image in a format whose size can be read from "
                        "its header (JPEG, PNG, TIFF, WebP, AVIF, BMP, GIF, JPEG 2000, PNM/PAM/PFM, HDR)")
    w, h = int(size[0]), int(size[1])
    if w <= 0 or h <= 0 or w * h > max_pixels:
        raise ItemError("too_large" if w * h > max_pixels else "unreadable_image",
                        f"{name}: {w}x{h} pixels " + (f"exceeds the limit of {max_pixels} (image.max_pixels)"
                                                       if w * h > max_pixels else "in its header"))
    k = _reduction(w * h, max_decode_pixels)
    is_jpeg = data[:3] == b"\xff\xd8\xff"
    buf = np.frombuffer(data, np.uint8)
    if alpha:
        img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
        if img is not None:
            img = _apply_orientation(_flatten_alpha(img), orientation)
    elif is_jpeg and k > 1:
        flag = {2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4}.get(k, cv2.IMREAD_REDUCED_COLOR_8)
        img = cv2.imdecode(buf, flag)  # applies EXIF orientation like IMREAD_COLOR
    else:
        img = cv2.imdecode(buf, cv2.IMREAD_COLOR)  # applies EXIF orientation, converts CMYK/gray/16-bit
    if img is None or img.size == 0:
        raise ItemError("unreadable_image", f"{name}: not a decodable image")
    if img.dtype != np.uint8:
        img = _to_uint8(img)
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    full = (w, h) if orientation < 5 else (h, w)
    if k == 1:
        return DecodedImage(np.ascontiguousarray(img), full)
    if is_jpeg and not alpha and k <= 8:
        scale = (1.0 / k, 1.0 / k)  # DCT scaling: output pixel i covers input pixels [k i, k i + k)
    else:
        target = (max(1, round(full[0] / k)), max(1, round(full[1] / k)))
        if (img.shape[1], img.shape[0]) != target:
            img = cv2.resize(img, target, interpolation=cv2.INTER_AREA)
        scale = (target[0] / full[0], target[1] / full[1])
    return DecodedImage(np.ascontiguousarray(img), full, scale)


def decode_image(data: bytes, name: str = "<bytes>", max_pixels: int = DEFAULT_MAX_PIXELS) -> np.ndarray:
    """Decode encoded image bytes to uint8 BGR (H, W, 3) at full size (see `decode_image_scaled`)."""
    return decode_image_scaled(data, name, max_pixels, None).image


def read_image_scaled(path: str | os.PathLike, limits: ImageSettings = ImageSettings()) -> DecodedImage:
    """Read an image file, reduced when larger than ``limits.max_decode_pixels`` (see
    `decode_image_scaled`). Raises ItemError ``missing_file``, ``not_a_file``, ``too_large`` & co."""
    p = os.fspath(path)
    data = read_regular_file(p, limits.max_bytes, "image")
    return decode_image_scaled(data, p, limits.max_pixels, limits.max_decode_pixels)


def read_image(path: str | os.PathLike, max_pixels: int = DEFAULT_MAX_PIXELS,
               max_bytes: int = DEFAULT_MAX_BYTES) -> np.ndarray:
    """Read an image file as uint8 BGR (H, W, 3) at full size. Raises ItemError
    ``missing_file``, ``not_a_file``, ``symlink_loop``, ``too_large``, ``unreadable_image`` & co."""
    p = os.fspath(path)
    return decode_image(read_regular_file(p, max_bytes, "image"), p, max_pixels)


def _to_uint8(img: np.ndarray) -> np.ndarray:
    if img.dtype == np.uint16:
        return (img >> 8).astype(np.uint8)
    if np.issubdtype(img.dtype, np.floating):
        return np.clip(img * 255.0, 0, 255).astype(np.uint8)
    return np.clip(img, 0, 255).astype(np.uint8)


def _flatten_alpha(img: np.ndarray) -> np.ndarray:
    """Composite a BGRA / gray+alpha image over white, returning BGR."""
    if img.dtype != np.uint8:
        img = _to_uint8(img)
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    if img.shape[2] == 2:  # gray + alpha
        img = cv2.cvtColor(img[:, :, 0], cv2.COLOR_GRAY2BGR), img[:, :, 1]
        bgr, a = img
    elif img.shape[2] == 4:
        bgr, a = img[:, :, :3], img[:, :, 3]
    else:
        return img[:, :, :3]
    a = a.astype(np.float32)[:, :, None] / 255.0
    return (bgr.astype(np.float32) * a + 255.0 * (1.0 - a) + 0.5).astype(np.uint8)


def encode_image(img: np.ndarray, fmt: str = "jpg", quality: int = 95) -> bytes:
    """Encode uint8 BGR (H, W, 3) as ``jpg`` (quality 1-100) or ``png`` bytes."""
    fmt = fmt.lower().lstrip(".")
    if fmt in ("jpg", "jpeg"):
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    elif fmt == "png":
        ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    else:
        raise ValueError(f"unknown image format {fmt!r} (expected jpg or png)")
    if not ok:
        raise RuntimeError(f"OpenCV could not encode a {img.shape} image as {fmt}")
    return buf.tobytes()
