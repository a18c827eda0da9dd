"""The mask -> pixel rules on hand-worked masks: ECoT's `mask_to_pos_naive` (`../shared/reference/ecot.md`
§3.1: the bottom-right-most pixel, minus width/16 and height/24, truncated toward zero) and the centroid."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lerobot_emma.gripper.pixel_rule import centroid_mask_pixel, ecot_mask_pixel, mask_pixel


def _mask(points: list[tuple[int, int]], size: tuple[int, int] = (256, 256)) -> np.ndarray:
    """(H, W) mask with the given (x, y) pixels set."""
    mask = np.zeros(size, dtype=bool)
    for x, y in points:
        mask[y, x] = True
    return mask


def _l_shape() -> np.ndarray:
    """A vertical bar x = 10, y = 10..40 and a foot y = 40, x = 10..30: 31 + 20 pixels."""
    return _mask([(10, y) for y in range(10, 41)] + [(x, 40) for x in range(11, 31)])


def test_ecot_rule_on_single_pixels():
    assert ecot_mask_pixel(_mask([(100, 50)])) == (84, 39)  # 100 - 16, int(50 - 10.667) = int(39.33)
    assert ecot_mask_pixel(_mask([(5, 3)])) == (-11, -7)  # int(-7.667) truncates toward zero
    assert ecot_mask_pixel(_mask([(40, 30)], (64, 64))) == (36, 27)  # 40 - 64/16, int(30 - 64/24)


def test_ecot_rule_takes_the_bottom_right_most_pixel_and_the_smaller_row_on_a_tie():
    assert ecot_mask_pixel(_l_shape()) == (14, 29)  # the foot's end (30, 40): 30 - 16, int(40 - 10.667)
    # (20, 30) and (30, 20) both sum to 50: the first in row-major order, row 20, wins
    assert ecot_mask_pixel(_mask([(20, 30), (30, 20), (1, 2)])) == (14, 9)


def test_ecot_rule_reads_an_empty_mask_as_pixel_zero():
    assert ecot_mask_pixel(np.zeros((256, 256), bool)) == (-16, -10)


def test_centroid_rule():
    assert centroid_mask_pixel(_mask([(100, 50)])) == (100.5, 50.5)  # pixel i covers [i, i + 1)
    # L: x sum 31 * 10 + (11 + ... + 30) = 310 + 410 = 720; y sum (10 + ... + 40) + 20 * 40 = 775 + 800
    x, y = centroid_mask_pixel(_l_shape())
    assert x == pytest.approx(720 / 51 + 0.5) and y == pytest.approx(1575 / 51 + 0.5)
    assert all(math.isnan(v) for v in centroid_mask_pixel(np.zeros((8, 8), bool)))


def test_rule_names_and_shapes_are_checked():
    assert mask_pixel(_mask([(100, 50)]), "ecot") == (84, 39)
    with pytest.raises(ValueError, match="pixel_rule"):
        mask_pixel(_mask([(1, 1)]), "median")
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        ecot_mask_pixel(np.zeros((2, 2, 2), bool))
