"""How a gripper mask becomes one pixel (numpy only).

- `ecot`: ECoT's `mask_to_pos_naive` (`../shared/reference/ecot.md` §3.1): the mask pixel that maximises
  x + y (the bottom-right-most; ties go to the first in row-major order, the smallest row), moved up-left
  by 1/16 of the width and 1/24 of the height (16 and 10.67 px on ECoT's 256 x 256 frames), then truncated
  toward zero. An empty mask reads as pixel (0, 0), so it gives (-16, -10) on a 256 frame, as ECoT's does.
  Emma-X's released CURRENT GRIPPER pixels come from ECoT's track, so this is the default wherever the
  pixel feeds an Emma-X or ECoT prompt or target.
- `centroid`: the mask's centre of mass, pixel i covering [i, i + 1) (so its centre is i + 0.5); NaN for
  an empty mask. Nearer the fingers' middle, but not what either release trained on.

Both return (x, y) in pixels of the mask's frame, x = column, y = row.
"""

from __future__ import annotations

import math

import numpy as np

PIXEL_RULES = ("ecot", "centroid")
ECOT_OFFSET_DIVISORS = (16, 24)  # ECoT subtracts width / 16 from x and height / 24 from y


def _mask(mask: np.ndarray) -> np.ndarray:
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise ValueError(f"a mask is (H, W), got shape {mask.shape}")
    return mask.astype(bool)


def ecot_mask_pixel(mask: np.ndarray) -> tuple[int, int]:
    """ECoT's pixel of an (H, W) mask (module docstring): ints, possibly negative."""
    mask = _mask(mask)
    height, width = mask.shape
    rows, cols = np.nonzero(mask)  # row-major order, so argmax's first maximum is the smallest row
    if len(rows):
        best = int(np.argmax(rows + cols))
        x, y = int(cols[best]), int(rows[best])
    else:
        x, y = 0, 0
    return math.trunc(x - width / ECOT_OFFSET_DIVISORS[0]), math.trunc(y - height / ECOT_OFFSET_DIVISORS[1])


def centroid_mask_pixel(mask: np.ndarray) -> tuple[float, float]:
    """The (H, W) mask's centre of mass in pixel-area coordinates; NaN for an empty mask."""
    rows, cols = np.nonzero(_mask(mask))
    if not len(rows):
        return math.nan, math.nan
    return float(cols.mean() + 0.5), float(rows.mean() + 0.5)


def mask_pixel(mask: np.ndarray, rule: str) -> tuple[float, float]:
    """The pixel of a mask by `rule` (one of `PIXEL_RULES`)."""
    if rule == "ecot":
        return ecot_mask_pixel(mask)
    if rule == "centroid":
        return centroid_mask_pixel(mask)
    raise ValueError(f"pixel_rule must be one of {PIXEL_RULES}, got {rule!r}")
