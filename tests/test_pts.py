"""Landmark point files: 300-W .pts, x y rows, CSV, 0/1-based, round trips and bad files."""

from __future__ import annotations

import numpy as np
import pytest

from facesynth import pts
from facesynth.errors import ItemError


def _points(n: int = 68, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    p = rng.uniform(-5.0, 3000.0, (n, 2)).astype(np.float32)
    p[:3] = [[0.0, 0.0], [0.3, 1e-4], [-0.75, 2.5]]  # near zero: where a 1-based shift loses digits
    return p


@pytest.mark.parametrize("fmt", pts.FORMATS)
@pytest.mark.parametrize("base", ["auto", 0, 1])
def test_round_trip_every_format_and_base(tmp_path, fmt, base):
    p = _points()
    f = pts.write_points(tmp_path / f"a.{fmt}", p, fmt, base=base)
    back = pts.read_points(f, base=base)
    assert back.dtype == np.float32 and back.shape == (68, 2)
    np.testing.assert_allclose(back, p, rtol=0, atol=2e-6)
    assert pts.detect_format(f.read_text()) == fmt


def test_pts_is_one_based_by_default(tmp_path):
    text = "version: 1\nn_points: 2\n{\n1 1\n10.5 20\n}\n"
    np.testing.assert_array_equal(pts.parse_points(text), [[0, 0], [9.5, 19]])
    np.testing.assert_array_equal(pts.parse_points(text, base=0), [[1, 1], [10.5, 20]])
    out = pts.format_points(np.array([[0, 0], [9.5, 19]], np.float32))
    assert out.splitlines()[:3] == ["version: 1", "n_points: 2", "{"]
    assert out.splitlines()[3] == "1.000000 1.000000" and out.splitlines()[-1] == "}"


def test_xy_rows_with_comments_are_zero_based():
    text = "# landmarks need to be in the form:\n# x    y\n59.000 104.000\n\n60 119\n"
    np.testing.assert_array_equal(pts.parse_points(text), [[59, 104], [60, 119]])
    assert pts.detect_format(text) == "xy"
    np.testing.assert_array_equal(pts.parse_points(text, base=1), [[58, 103], [59, 118]])


def test_csv_header_rows_and_single_row():
    assert pts.detect_format("x,y\n1,2\n3,4\n") == "csv"
    np.testing.assert_array_equal(pts.parse_points("x,y\n1,2\n3,4\n"), [[1, 2], [3, 4]])
    np.testing.assert_array_equal(pts.parse_points("1,2,3,4,5,6\n", fmt="csv"), [[1, 2], [3, 4], [5, 6]])


def test_shared_ground_truth_files(gt_dir):
    e = pts.read_points(gt_dir / "einstein.pts", n_points=68)  # 300-W, 1-based
    first = [float(v) for v in (gt_dir / "einstein.pts").read_text().splitlines()[3].split()]
    np.testing.assert_allclose(e[0], np.array(first) - 1, atol=1e-4)
    f = pts.read_points(gt_dir / "fsa_input_1.pts", n_points=68)  # x y rows, 0-based, '#' comments
    np.testing.assert_array_equal(f[0], [59, 104])


@pytest.mark.parametrize("text, needle", [
    ("version: 1\nn_points: 68\n{\n1 2\n}\n", "n_points: 68 but has 1"),
    ("version: 1\nn_points: 1\n{\n1 2\n", "closing"),
    ("1 2\nfoo bar\n", "not numbers"),
    ("1 2 3\n", "2 values"),
    ("1 2 3\n4\n", "2 values"),  # an even count of numbers is not enough: two per line
    ("# only a comment\n", "no points"),
    ("1 nan\n", "non-finite"),
])
def test_malformed_text_is_bad_landmarks(text, needle):
    with pytest.raises(ItemError) as e:
        pts.parse_points(text, "f.pts")
    assert e.value.code == "bad_landmarks" and needle in e.value.message


def test_wrong_count_and_missing_file(tmp_path):
    (tmp_path / "five.txt").write_text("1 2\n" * 5)
    with pytest.raises(ItemError) as e:
        pts.read_points(tmp_path / "five.txt", n_points=68)
    assert e.value.code == "bad_landmarks" and "5 points, expected 68" in e.value.message
    with pytest.raises(ItemError) as e:
        pts.read_points(tmp_path / "nope.pts")
    assert e.value.code == "missing_file"
