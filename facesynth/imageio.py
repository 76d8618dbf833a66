"""Robust image reading and encoding shared by every stage.

Every stage reads inputs through `read_image`, so grayscale, RGBA, 16-bit, CMYK JPEG and
EXIF-rotated inputs come out the same way: uint8 BGR (H, W, 3), and bad files raise
`ItemError` with a reason code instead of crashing a worker.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from .config import Field, settings_class
from .errors import ItemError

DEFAULT_MAX_PIXELS = 100_000_000  # refuse decompression bombs (e.g. a 30000x30000 PNG)

# the ``image`` section of every stage that decodes images
IMAGE_SCHEMA = {
    "image": {
        "max_pixels": Field(DEFAULT_MAX_PIXELS, int, "refuse images with more pixels than this "
                            "(decompression bombs) as too_large", check=lambda v: None if v > 0 else "must be > 0"),
    },
}
ImageSettings = settings_class("image", IMAGE_SCHEMA["image"])


def _header(data: bytes) -> tuple[tuple[int, int] | None, bool, int]:
    """((width, height) or None if unknown, has an alpha channel, EXIF orientation 1-8) from
    the file header, without decoding the pixels (one PIL open)."""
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


def decode_image(data: bytes, name: str = "<bytes>", max_pixels: int = DEFAULT_MAX_PIXELS) -> np.ndarray:
    """Decode encoded image bytes to uint8 BGR (H, W, 3), honouring EXIF orientation.

    Alpha is composited over white; 16-bit is scaled to 8-bit; gray is replicated.
    Raises ItemError ``empty_file``, ``too_large`` or ``unreadable_image``.
    """
    if len(data) == 0:
        raise ItemError("empty_file", f"{name}: file is empty (0 bytes)")
    size, alpha, orientation = _header(data)
    if size is not None and size[0] * size[1] > max_pixels:
        raise ItemError("too_large", f"{name}: {size[0]}x{size[1]} pixels exceeds the limit of "
                        f"{max_pixels} (image.max_pixels)")
    buf = np.frombuffer(data, np.uint8)
    if alpha:
        img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
        if img is not None:
            img = _apply_orientation(_flatten_alpha(img), orientation)
    else:
        img = cv2.imdecode(buf, cv2.IMREAD_COLOR)  # applies EXIF orientation, converts CMYK/gray/16-bit
    if img is None or img.size == 0:
        raise ItemError("unreadable_image", f"{name}: not a decodable image")
    if img.dtype != np.uint8:
        img = _to_uint8(img)
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    return np.ascontiguousarray(img)


def read_image(path: str | os.PathLike, max_pixels: int = DEFAULT_MAX_PIXELS) -> np.ndarray:
    """Read an image file as uint8 BGR (H, W, 3). Raises ItemError ``missing_file`` & co."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except FileNotFoundError:
        raise ItemError("missing_file", f"{p}: no such file") from None
    except IsADirectoryError:
        raise ItemError("unreadable_image", f"{p}: is a directory") from None
    except PermissionError:
        raise ItemError("unreadable_image", f"{p}: permission denied") from None
    return decode_image(data, str(p), max_pixels)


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
