"""Frames with the reasoning drawn on them: gripper now -> look-ahead arrow, segment colour, caption band."""

from __future__ import annotations

import math
import textwrap
from functools import cache

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from lerobot_emma.viz.episode import EpisodeView

# tab10: segment k is drawn in PALETTE[k % 10]
PALETTE = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
           (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)]  # fmt: skip
LOOKAHEAD_COLOUR = (255, 255, 255)
BAND_COLOUR = (20, 20, 20)
TEXT_COLOUR = (235, 235, 235)


def segment_colour(segment: int) -> tuple[int, int, int]:
    return PALETTE[segment % len(PALETTE)]


@cache
def _font(size: int) -> ImageFont.FreeTypeFont:
    """DejaVu Sans as matplotlib ships it, so text renders the same on machines without system fonts."""
    from matplotlib import font_manager

    return ImageFont.truetype(font_manager.findfont("DejaVu Sans"), size)


def _wrapped(text: str, font: ImageFont.FreeTypeFont, width: int) -> list[str]:
    chars = max(10, int(width / max(font.getlength("n"), 1)))
    return textwrap.wrap(text, chars) or [""]


def _to_px(point: np.ndarray, size: int) -> tuple[float, float] | None:
    """Image fractions -> display pixel, None if unknown."""
    if not np.isfinite(point).all():
        return None
    return float(point[0]) * size, float(point[1]) * size


def _arrow(draw: ImageDraw.ImageDraw, start: tuple, end: tuple, colour: tuple, width: int) -> None:
    draw.line([start, end], fill=colour, width=width)
    angle = math.atan2(end[1] - start[1], end[0] - start[0])
    head = 3 * width + 4
    left = (end[0] - head * math.cos(angle - 0.5), end[1] - head * math.sin(angle - 0.5))
    right = (end[0] - head * math.cos(angle + 0.5), end[1] - head * math.sin(angle + 0.5))
    draw.polygon([end, left, right], fill=colour)


def draw_markers(image: Image.Image, now: np.ndarray, target: np.ndarray, colour: tuple) -> None:
    """Filled dot at the current gripper pixel, ring at the look-ahead pixel, arrow between them."""
    size = image.width
    draw = ImageDraw.Draw(image)
    radius = max(4, size // 48)
    here, there = _to_px(now, size), _to_px(target, size)
    if here and there and np.hypot(there[0] - here[0], there[1] - here[1]) > 2 * radius:
        _arrow(draw, here, there, LOOKAHEAD_COLOUR, max(2, radius // 2))
    if there:
        box = [there[0] - radius, there[1] - radius, there[0] + radius, there[1] + radius]
        draw.ellipse(box, outline=LOOKAHEAD_COLOUR, width=max(2, radius // 2))
    if here:
        draw.ellipse([here[0] - radius, here[1] - radius, here[0] + radius, here[1] + radius], fill=colour,
                     outline=(255, 255, 255), width=1)  # fmt: skip


def render_frame(view: EpisodeView, t: int, size: int = 384) -> Image.Image:
    """Frame t upscaled to `size` px square, with markers, a segment chip and a caption band below."""
    segment = int(view.segment_ids[t])
    chip = f" segment {segment + 1}/{int(view.segment_ids[-1]) + 1}  t={t} -> {int(view.lookahead[t])} "
    return annotated_frame(
        view.frames[t],
        size,
        now=view.gripper_px[t],
        target=view.lookahead_px[t],
        colour=segment_colour(segment),
        chip=chip,
        lines=_caption(view, t, size),
    )


def annotated_frame(
    frame: np.ndarray,
    size: int,
    now: np.ndarray,
    target: np.ndarray,
    colour: tuple[int, int, int],
    chip: str,
    lines: list[str],
) -> Image.Image:
    """An (H, W, 3) frame upscaled to `size` square with gripper markers (image fractions, NaN = none),
    a `chip` label top-left and the already wrapped `lines` in a caption band below."""
    image = Image.fromarray(frame).resize((size, size), Image.BICUBIC)
    draw_markers(image, now, target, colour)
    font = _font(max(11, size // 30))
    draw = ImageDraw.Draw(image)
    draw.rectangle([0, 0, font.getlength(chip) + 4, font.size + 8], fill=colour)
    draw.text((2, 3), chip, font=font, fill=(255, 255, 255))
    band = Image.new("RGB", (size, (font.size + 4) * len(lines) + 10), BAND_COLOUR)
    band_draw = ImageDraw.Draw(band)
    band_draw.rectangle([0, 0, 5, band.height], fill=colour)
    for i, line in enumerate(lines):
        band_draw.text((10, 5 + i * (font.size + 4)), line, font=font, fill=TEXT_COLOUR)
    composed = Image.new("RGB", (size, size + band.height))
    composed.paste(image, (0, 0))
    composed.paste(band, (0, size))
    return composed


def caption_lines(parts: list[str], size: int) -> list[str]:
    """Non-empty caption parts wrapped to a `size`-wide band."""
    font = _font(max(11, size // 30))
    return [line for part in parts if part for line in _wrapped(part, font, size - 16)]


def same_size(frames: list[Image.Image]) -> list[Image.Image]:
    """Frames padded to the widest/tallest (even) size, as video frames must be."""
    width = max(f.width for f in frames)
    height = max(f.height for f in frames)
    width, height = width + width % 2, height + height % 2  # even sizes for yuv420p video
    padded = []
    for frame in frames:
        canvas = Image.new("RGB", (width, height), BAND_COLOUR)
        canvas.paste(frame, (0, 0))
        padded.append(canvas)
    return padded


def _caption(view: EpisodeView, t: int, size: int) -> list[str]:
    gripper = "gripper pixel unknown" if not np.isfinite(view.gripper_px[t]).all() else ""
    parts = [
        f"Task: {view.task}",
        f"Subtask: {view.subtasks[t] or '(not annotated)'}",
        f"Reason: {view.reasons[t] or '(not annotated)'}",
        f"Plan: {view.motion_plans[t]}",
        gripper,
    ]
    return caption_lines(parts, size)


def render_episode(view: EpisodeView, size: int = 384) -> list[Image.Image]:
    """Every frame rendered; all the same height (the tallest caption), as video frames must be."""
    return same_size([render_frame(view, t, size) for t in range(len(view))])


def contact_sheet(view: EpisodeView, thumb: int = 192, columns: int = 4) -> Image.Image:
    """The first frame of every segment with its number and subtask, in a grid."""
    starts = view.segment_starts.tolist()
    font = _font(max(10, thumb // 16))
    captions = [
        _wrapped(f"{k + 1}. {view.subtasks[s] or 'segment ' + str(k + 1)} (t={s})", font, thumb - 8)[:3]
        for k, s in enumerate(starts)
    ]
    cell_height = thumb + 3 * (font.size + 3) + 8
    columns = min(columns, len(starts))
    rows = math.ceil(len(starts) / columns)
    sheet = Image.new("RGB", (columns * thumb, rows * cell_height), BAND_COLOUR)
    draw = ImageDraw.Draw(sheet)
    for k, (start, caption) in enumerate(zip(starts, captions, strict=True)):
        x, y = (k % columns) * thumb, (k // columns) * cell_height
        image = Image.fromarray(view.frames[start]).resize((thumb, thumb), Image.BICUBIC)
        sheet.paste(image, (x, y))
        draw.rectangle([x, y + thumb, x + thumb - 1, y + thumb + 4], fill=segment_colour(k))
        for i, line in enumerate(caption):
            draw.text((x + 4, y + thumb + 6 + i * (font.size + 3)), line, font=font, fill=TEXT_COLOUR)
    return sheet
