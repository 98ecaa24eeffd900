"""Draws a completed frame (`render`): the skeleton over an image or a blank canvas.

Observed keypoints are solid dots in `OBSERVED`; imputed ones are dots in `IMPUTED` with
their uncertainty circle (the radius that holds the true position with 90 % probability, as
the server gives it); a bone to an imputed keypoint is dashed in `IMPUTED`; keypoints that
stayed missing, and their bones, are not drawn. A legend names the marks and each person's
part statuses. The service's demo page (``GET /demo``) draws with the same scheme.

Needs Pillow (``pip install 'sdr-gain-client[render]'``); it is imported only here.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Final

import numpy as np
from numpy.typing import NDArray
from PIL import Image, ImageDraw, ImageFont

from .layouts import BONES
from .result import Completion

RGB = tuple[int, int, int]

OBSERVED: Final[RGB] = (31, 111, 208)
"""Colour of observed keypoints and of the bones between them."""
IMPUTED: Final[RGB] = (232, 89, 12)
"""Colour of imputed keypoints, their uncertainty circles and the (dashed) bones to them."""
BLANK: Final[RGB] = (255, 255, 255)
TEXT: Final[RGB] = (29, 29, 29)
CIRCLE_LEVEL: Final = 0.9
"""The probability whose radius is drawn around each imputed keypoint."""

_SCALE_PX: Final = 640  # marks are sized for a picture of this size, and scaled with it


def _unit(size: tuple[int, int]) -> float:
    return max(1.0, min(size) / _SCALE_PX)


def legend_lines(done: Completion) -> list[str]:
    """The legend's per-person lines: each person's part statuses (ASCII: Pillow's bundled
    font has no dashes)."""
    return [
        f"person {p} - " + ", ".join(f"{name}: {status}" for name, status in parts.items())
        for p, parts in enumerate(done.parts)
    ]


def _legend_height(done: Completion, unit: float) -> int:
    return int((26 + 18 * len(legend_lines(done)) + 10) * unit)


def joint_pixels(
    done: Completion,
    *,
    size: tuple[int, int] = (640, 640),
    on_image: bool = False,
) -> NDArray[np.float64]:
    """(N, K, 2): where `render` draws each keypoint (NaN where it draws none). On an image
    the keypoints' own pixels; on a blank canvas of `size` the poses (with their circles)
    fitted in below the legend."""
    return _view(done, size, on_image)[0]


def _view(
    done: Completion, size: tuple[int, int], on_image: bool
) -> tuple[NDArray[np.float64], float]:
    """The drawn positions of the keypoints, and the scale from the input's pixels."""
    xy = np.where(done.imputed[..., None] | ~done.missing[..., None], done.xy, np.nan)
    have = ~np.isnan(xy[..., 0])
    if on_image or not have.any():
        return xy, 1.0
    unit = _unit(size)
    pts, rr = xy[have], np.nan_to_num(_circle_radii(done))[have]
    x0, y0 = (pts - rr[:, None]).min(axis=0)
    x1, y1 = (pts + rr[:, None]).max(axis=0)
    top, margin = _legend_height(done, unit), 24 * unit
    w, h = max(x1 - x0, 1.0), max(y1 - y0, 1.0)
    s = float(min((size[0] - 2 * margin) / w, (size[1] - top - margin) / h))
    ox = (size[0] - s * w) / 2
    oy = top + (size[1] - top - margin - s * h) / 2
    return np.stack([ox + (xy[..., 0] - x0) * s, oy + (xy[..., 1] - y0) * s], axis=-1), s


def _circle_radii(done: Completion) -> NDArray[np.float64]:
    """(N, K): the radius drawn around each keypoint, pixels of the input; NaN for none."""
    if not np.isclose(done.radius_levels, CIRCLE_LEVEL).any():
        return np.full(done.imputed.shape, np.nan)
    return np.where(done.imputed, done.radius_at(CIRCLE_LEVEL), np.nan)


def render(
    done: Completion,
    *,
    image: str | Path | Image.Image | None = None,
    size: tuple[int, int] = (640, 640),
) -> Image.Image:
    """The frame drawn (RGB): over `image` (a path or a PIL image; the keypoints are its
    pixels) or, without one, on a blank canvas of `size` with the poses fitted in."""
    if image is None:
        base = Image.new("RGB", size, BLANK)
    elif isinstance(image, Image.Image):
        base = image.convert("RGB")
    else:
        with Image.open(image) as opened:
            base = opened.convert("RGB")
    unit = _unit(base.size)
    at, scale = _view(done, base.size, image is not None)

    # translucent circles first, on their own layer; bones and dots over them
    overlay = Image.new("RGBA", base.size, (0, 0, 0, 0))
    circles = ImageDraw.Draw(overlay)
    radii = _circle_radii(done) * scale
    for (x, y), r in zip(at.reshape(-1, 2), radii.reshape(-1), strict=True):
        if not (math.isnan(x) or math.isnan(r)):
            circles.ellipse(
                (x - r, y - r, x + r, y + r),
                fill=(*IMPUTED, 32), outline=(*IMPUTED, 255), width=max(1, round(1.5 * unit)),
            )  # fmt: skip
    _legend_box(done, ImageDraw.Draw(overlay), unit, on_image=image is not None)
    picture = Image.alpha_composite(base.convert("RGBA"), overlay).convert("RGB")
    draw = ImageDraw.Draw(picture)
    width = max(1, round(3 * unit))
    for pose, imputed in zip(at, done.imputed, strict=True):
        for a, b in BONES[done.layout]:
            if np.isnan(pose[[a, b]]).any():
                continue
            pa, pb = (float(pose[a, 0]), float(pose[a, 1])), (float(pose[b, 0]), float(pose[b, 1]))
            if imputed[a] or imputed[b]:
                _dashed(draw, pa, pb, IMPUTED, width, 8 * unit, 6 * unit)
            else:
                draw.line((pa, pb), fill=OBSERVED, width=width)
        for (x, y), imp in zip(pose, imputed, strict=True):
            if not math.isnan(x):
                _dot(draw, x, y, 6 * unit, IMPUTED if imp else OBSERVED)
    _legend(done, draw, unit)
    return picture


def _dot(draw: ImageDraw.ImageDraw, x: float, y: float, r: float, color: RGB) -> None:
    draw.ellipse((x - r, y - r, x + r, y + r), fill=color)


def _dashed(
    draw: ImageDraw.ImageDraw,
    a: tuple[float, float],
    b: tuple[float, float],
    color: RGB,
    width: int,
    dash: float,
    gap: float,
) -> None:
    """A dashed line from `a` to `b` (Pillow draws solid lines only)."""
    length = math.dist(a, b)
    if length == 0:
        return
    ux, uy = (b[0] - a[0]) / length, (b[1] - a[1]) / length
    pos = 0.0
    while pos < length:
        end = min(pos + dash, length)
        draw.line(
            ((a[0] + ux * pos, a[1] + uy * pos), (a[0] + ux * end, a[1] + uy * end)),
            fill=color, width=width,
        )  # fmt: skip
        pos = end + gap


def _font(unit: float) -> ImageFont.FreeTypeFont | ImageFont.ImageFont:
    # Pillow's own bundled font: nothing is read from the system or the network
    return ImageFont.load_default(size=13 * unit)


def _legend_box(done: Completion, draw: ImageDraw.ImageDraw, unit: float, on_image: bool) -> None:
    """A translucent white box under the legend, so that it reads over an image."""
    if on_image:
        width = max(560 * unit, max((len(t) for t in legend_lines(done)), default=0) * 7.5 * unit)
        draw.rectangle((0, 0, width, _legend_height(done, unit)), fill=(255, 255, 255, 200))


def _legend(done: Completion, draw: ImageDraw.ImageDraw, unit: float) -> None:
    font = _font(unit)
    y = 16 * unit

    def text(t: str, x: float, y: float) -> None:
        draw.text((x * unit, y), t, fill=TEXT, font=font, anchor="lm")

    _dot(draw, 18 * unit, y, 6 * unit, OBSERVED)
    text("observed", 30, y)
    _dot(draw, 118 * unit, y, 6 * unit, IMPUTED)
    text("imputed", 130, y)
    r = 9 * unit
    draw.ellipse((218 * unit - r, y - r, 218 * unit + r, y + r), outline=IMPUTED,
                 width=max(1, round(1.5 * unit)))  # fmt: skip
    text(f"{CIRCLE_LEVEL:.0%} radius".replace("%", " %"), 232, y)
    _dashed(draw, (320 * unit, y), (360 * unit, y), IMPUTED, max(1, round(3 * unit)),
            8 * unit, 6 * unit)  # fmt: skip
    text("bone to an imputed joint", 366, y)
    for i, line in enumerate(legend_lines(done)):
        text(line, 12, (44 + 18 * i) * unit)
