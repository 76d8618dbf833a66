"""Robust decoding: EXIF orientation with and without alpha, conversions, bad files."""

from __future__ import annotations

import io

import numpy as np
import pytest
from PIL import Image, ImageOps

from facesynth.errors import ItemError
from facesynth.imageio import decode_image, encode_image, read_image


@pytest.mark.parametrize("mode", ["RGB", "RGBA"])
@pytest.mark.parametrize("orientation", range(1, 9))
def test_exif_orientation_matches_pillow(mode, orientation):
    rng = np.random.default_rng(orientation)
    arr = rng.integers(0, 255, (5, 7, len(mode)), dtype=np.uint8)
    if mode == "RGBA":
        arr[..., 3] = 255
    im = Image.fromarray(arr, mode)
    exif = im.getexif()
    exif[0x0112] = orientation
    buf = io.BytesIO()
    im.save(buf, "PNG", exif=exif.tobytes())
    data = buf.getvalue()
    ref = np.asarray(ImageOps.exif_transpose(Image.open(io.BytesIO(data))).convert("RGB"))[:, :, ::-1]
    got = decode_image(data)
    assert got.shape == ref.shape and np.array_equal(got, ref)


def test_alpha_composited_over_white_and_16bit_scaled():
    rgba = np.zeros((4, 4, 4), np.uint8)
    rgba[..., 0] = 200
    rgba[:2, :, 3] = 255  # top opaque red, bottom transparent
    buf = io.BytesIO()
    Image.fromarray(rgba, "RGBA").save(buf, "PNG")
    img = decode_image(buf.getvalue())
    assert img.shape == (4, 4, 3) and tuple(img[0, 0]) == (0, 0, 200) and tuple(img[3, 3]) == (255, 255, 255)
    import cv2

    ok, png16 = cv2.imencode(".png", np.full((3, 3), 65535, np.uint16))
    assert tuple(decode_image(png16.tobytes())[1, 1]) == (255, 255, 255)


def test_bad_files_have_reasons(tmp_path):
    with pytest.raises(ItemError) as e:
        read_image(tmp_path / "nope.jpg")
    assert e.value.code == "missing_file"
    (tmp_path / "empty.jpg").write_bytes(b"")
    with pytest.raises(ItemError) as e:
        read_image(tmp_path / "empty.jpg")
    assert e.value.code == "empty_file"
    (tmp_path / "text.jpg").write_bytes(b"hello, not an image")
    with pytest.raises(ItemError) as e:
        read_image(tmp_path / "text.jpg")
    assert e.value.code == "unreadable_image"
    big = encode_image(np.zeros((200, 300, 3), np.uint8), "png")
    with pytest.raises(ItemError) as e:
        decode_image(big, "big.png", max_pixels=10_000)
    assert e.value.code == "too_large" and "200" in e.value.message
