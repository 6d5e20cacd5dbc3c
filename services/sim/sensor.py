"""The ZED2-like head camera: what a stereo camera's images and depth look like, from a render.

The renderer gives perfect images and exact depth. A ZED2 gives neither:

- **RGB**: a per-scene exposure and white balance (auto-exposure and auto-white-balance settle
  differently in each cell and light), and per-frame sensor noise (read noise + shot noise).
- **Depth** from stereo matching of the rectified pair (same K, parallel optical axes, 0.12 m
  baseline along the left camera's +x): a disparity d = f·B/z with sub-pixel noise, so the depth
  error grows with z²; holes where the partner camera cannot see the point (occlusion, and the
  image border it does not cover), holes and extra noise where the image has no texture to
  match, flying pixels at depth discontinuities (the matching window mixes foreground and
  background), a few random dropouts, nothing outside the measurable range.

Why a disparity-domain model and not OpenCV's semi-global matching on the rendered pair: the
twin's surfaces are flat colours (the table, every object), where real surfaces carry
micro-texture. StereoSGBM on the rendered pair (640x360, block 5, uniqueness 10, LR check 1 px,
speckle filter) left 40 % of the scene without depth and median errors of 5-8 cm — holes over the
table and objects that no ZED2 has (docs/sim.md has the figures). On the textured floor, where it
does match, its sub-pixel disparity error sets the scale of this model's noise.

The partner camera is not rendered: what it sees is reconstructed from this camera's own render
(continued past the image border on the partner's side), :func:`matchable`.

Every random draw comes from the scene's seed (services/sim/variation.py): per-scene gains from
``variation_rng(scene, "exposure")``, the per-scene unit noise field (:class:`NoiseField`) from
``variation_rng(scene, "sensor noise")``, each frame's window of it and its other noise from
``frame_rng(scene, camera, seq)``.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np

from services.sim.revision import SENSORS  # noqa: F401  (re-exported: the sensor names live in revision.py)
from services.sim.variation import strong, variation_rng
from shared.objects.scenes import Scene
from shared.robot import description as d

# --- RGB -----------------------------------------------------------------------------------------
# Exposure gain (log-normal, clipped): auto-exposure settles within about ±20 % (moderate) of the
# nominal; the "background" split's lights and table looks make it wander ±50 %.
EXPOSURE_SIGMA = {"moderate": 0.08, "strong": 0.2}
EXPOSURE_RANGE = {"moderate": (0.8, 1.25), "strong": (0.6, 1.6)}
# White balance: red and blue gains relative to green; auto white balance misses by a few % under
# one light, by 10-15 % under coloured or mixed light.
WHITE_BALANCE_SIGMA = {"moderate": 0.03, "strong": 0.08}
WHITE_BALANCE_RANGE = {"moderate": (0.92, 1.08), "strong": (0.8, 1.2)}
# Sensor noise on 8-bit values: variance = READ_NOISE² + SHOT_NOISE_GAIN * value. A small-pixel
# CMOS sensor (the ZED2's 2 µm pixels) at indoor light: ~2 DN read noise, and shot noise of
# ~3 DN at mid-grey (0.035 DN per DN).
READ_NOISE_DN = 2.0
SHOT_NOISE_GAIN = 0.035

# --- depth -----------------------------------------------------------------------------------------
# ZED2 specification: depth accuracy < 1 % of range up to 3 m. As a disparity error this is
# sigma_d = 0.01 m * f * B / (1 m)² at 1 m (0.35 px at 640x360), constant in disparity, so the
# depth error is sigma_d * z² / (f B): 1 cm at 1 m, 4 mm at 0.6 m. SGBM on the textured floor of
# the twin (docs/sim.md) measures 0.2-0.4 px, the same order.
DEPTH_SIGMA_AT_1M = 0.01
NOISE_CORRELATION_PX = 4            # the noise is correlated over a matching window (~4 px)
SUBPIXEL = 16                       # disparities in 1/16 px, as SGBM's
MIN_DEPTH = 0.3                     # ZED2: 0.3 m minimum depth
TEXTURE_WINDOW = 7                  # px, the window the local texture is measured over
TEXTURE_REFERENCE = 12.0            # mean |gradient| (8-bit Sobel/8) at which matching is sure
LOW_TEXTURE_NOISE_GAIN = 0.5        # sigma_d x (1 + gain) where there is no texture at all
# Real "low-texture" surfaces carry micro-texture the ZED2 matches most of; the twin's surfaces
# are all flat colours. Holes in blobs (~8 px) over 3 % of an untextured area keep the twin's
# depth as patchy as a ZED2's over a plain table, not empty.
LOW_TEXTURE_HOLE_FRACTION = 0.03
HOLE_BLOB_PX = 8
OCCLUSION_TOLERANCE = 0.01          # m (+1 % of range): the partner sees a point nearer than this
# The partner's view is reconstructed from the camera's own render, continued this far past the
# image border on the partner's side (the strip the partner sees and the camera does not): an
# occluder there at depth z hides points up to f·B/z px inside the image. 128 px at 640x360
# (f·B = 34.6 px·m) takes occluders from 0.27 m on (the arms' upper links at the image's lower
# corners); 192 px (0.18 m) changes no pixel on the task scenes of docs/sim.md.
BEYOND_FRACTION = 0.2               # of the image width
FLYING_EDGE_PX = 1.0                # disparity step that makes a depth discontinuity
FLYING_FRACTION = 0.35              # of the pixels on a discontinuity, mixed fore/background
DROPOUT_FRACTION = 0.002            # random single-pixel dropouts


@dataclass(frozen=True)
class Exposure:
    gain: float
    white_balance: tuple[float, float, float]   # per channel (R, G, B), G = 1

    @property
    def channel_gains(self) -> np.ndarray:
        return np.float32(self.gain) * np.asarray(self.white_balance, dtype=np.float32)

    def to_json(self) -> dict:
        return {"gain": self.gain, "white_balance": list(self.white_balance)}


def draw_exposure(scene: Scene) -> Exposure:
    level = "strong" if strong(scene.split) else "moderate"
    rng = variation_rng(scene, "exposure")
    gain = float(np.clip(math.exp(rng.normal(0.0, EXPOSURE_SIGMA[level])), *EXPOSURE_RANGE[level]))
    r, b = np.clip(1.0 + rng.normal(0.0, WHITE_BALANCE_SIGMA[level], 2), *WHITE_BALANCE_RANGE[level])
    return Exposure(gain, (float(r), 1.0, float(b)))


# --- per-frame noise --------------------------------------------------------------------------------
# The unit Gaussian noise of a frame (the R, G, B read + shot noise and the depth's uncorrelated
# disparity noise) is a window of a per-scene field of i.i.d. N(0, 1), drawn once, at a per-frame
# offset and row order: drawing 920 000 fresh normals costs ~11 ms a frame at 640x360, taking a
# window ~nothing. Within a frame the noise is exactly i.i.d. N(0, 1) (a window of an i.i.d.
# field). Two frames at different offsets use different cells of the field at every pixel, so a
# pixel's noise over frames is independent, its temporal mean and variance are those of fresh
# noise, and frame differences carry noise of twice the variance, as for fresh noise. What
# differs: frame t's noise pattern is frame t''s shifted (only a consumer registering whole
# noise patterns across frames could tell), and a pair of frames repeats one exactly with
# probability 1 / (129² x 2) = 3e-5 (a static scene then gives the same frame twice).
NOISE_FIELD_MARGIN = 128     # px: offsets 0..128 in x and y


class NoiseField:
    """The per-scene unit noise field, sampled one frame at a time (see above)."""

    def __init__(self, rng: np.random.Generator, shape: tuple[int, int]):
        h, w = shape
        self.shape = (h, w)
        m = NOISE_FIELD_MARGIN
        self.rgb = rng.standard_normal((h + m, w + m, 3), dtype=np.float32)
        self.depth = rng.standard_normal((h + m, w + m), dtype=np.float32)

    def sample(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """(RGB noise (h, w, 3), depth noise (h, w)) of one frame: views of the field, unit
        normal; the offset and the row order come from ``rng`` (the frame's stream)."""
        h, w = self.shape
        oy, ox = (int(v) for v in rng.integers(0, NOISE_FIELD_MARGIN + 1, 2))
        rows = slice(oy, oy + h) if rng.integers(0, 2) else slice(oy + h - 1, oy - 1 if oy else None, -1)
        return self.rgb[rows, ox:ox + w], self.depth[rows, ox:ox + w]


def apply_rgb(rgb: np.ndarray, exposure: Exposure, noise) -> np.ndarray:
    """Exposure, white balance, then read + shot noise; uint8 (h, w, 3).

    ``noise``: the frame's unit normal noise (h, w, 3), or a Generator to draw it from."""
    if isinstance(noise, np.random.Generator):
        noise = noise.standard_normal(rgb.shape, dtype=np.float32)
    gains = tuple(float(g) for g in exposure.channel_gains) + (0.0,)
    x = cv2.multiply(np.ascontiguousarray(rgb), gains, dtype=cv2.CV_32F)
    x = cv2.min(x, (255.0,) * 4)   # a scalar per channel (a bare float is channel 0's only)
    sigma = cv2.sqrt(cv2.addWeighted(x, SHOT_NOISE_GAIN, x, 0.0, READ_NOISE_DN ** 2))
    if noise.dtype != np.float32 or noise.strides[1:] != (12, 4):   # OpenCV takes rows at any stride
        noise = np.ascontiguousarray(noise, dtype=np.float32)
    y = cv2.multiply(sigma, noise)
    y = cv2.add(y, x)
    # Rounded to the nearest 8-bit value, clipped to [0, 255].
    return cv2.convertScaleAbs(cv2.max(y, (0.0,) * 4))


def _texture(gray: np.ndarray) -> np.ndarray:
    """Mean absolute intensity gradient over the matching window (8-bit units)."""
    gx = cv2.Sobel(gray, cv2.CV_16S, 1, 0, ksize=3)
    gy = cv2.Sobel(gray, cv2.CV_16S, 0, 1, ksize=3)
    magnitude = cv2.add(cv2.absdiff(gx, 0), cv2.absdiff(gy, 0), dtype=cv2.CV_32F)
    return cv2.blur(magnitude, (TEXTURE_WINDOW, TEXTURE_WINDOW)) * np.float32(1 / 8)


def _smooth_field(rng: np.random.Generator, shape: tuple[int, int], cell: int) -> np.ndarray:
    """Unit-variance Gaussian noise correlated over ~``cell`` px."""
    h, w = shape
    small = rng.standard_normal((max(1, h // cell + 2), max(1, w // cell + 2)), dtype=np.float32)
    big = cv2.resize(small, (w + 2 * cell, h + 2 * cell), interpolation=cv2.INTER_LINEAR)
    big = big[cell:cell + h, cell:cell + w]
    return big * np.float32(1 / 0.68)   # bilinear interpolation shrinks the std to ~0.68


@functools.lru_cache(maxsize=8)
def _zbuffer_layout(h: int, source_width: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """For a flat (h·source_width) image: each pixel's row start in a flat z-buffer of rows
    width + 2 wide (a column -1 and a column width take what lands outside the image), and
    whether the pixel has a right neighbour in its row."""
    starts = np.repeat(np.arange(h, dtype=np.int32) * np.int32(width + 2) + np.int32(1), source_width)
    inner = np.ones((h, source_width), bool)
    inner[:, -1] = False
    starts.flags.writeable = inner.flags.writeable = False
    return starts, inner.reshape(-1)


def partner_disparity(disparity: np.ndarray, partner_side: int, first_column: int = 0,
                      width: int | None = None) -> np.ndarray:
    """What the partner camera of the rectified pair sees, as disparity (h, width; 0 = nothing),
    reconstructed from this camera's disparity (0 = no surface; its column 0 is this camera's
    column ``first_column``: a render may reach past this image's border; ``width`` the
    partner's image width, default the disparity's).

    Each row's surface, a polyline through the pixel centres broken at disparity steps >=
    ``FLYING_EDGE_PX``, is carried to the partner's columns (u - partner_side·d) and z-buffered
    there (the nearest surface wins), the disparity interpolated along each piece (over a
    plane, disparity is affine in the image) and sampled at the partner's pixel centres, as a
    render of the partner samples it. What this misses is the partner's view of surfaces this
    camera's render does not see (docs/sim.md: how rarely that changes the occlusion test)."""
    h, source_width = disparity.shape
    width = source_width if width is None else width
    starts, inner = _zbuffer_layout(h, source_width, width)
    d = disparity.reshape(-1)
    columns = np.arange(first_column, first_column + source_width, dtype=np.float32)
    x = (columns[None, :] - np.float32(partner_side) * disparity).reshape(-1)
    zbuf = np.zeros((h, width + 2), np.float32)
    flat = zbuf.reshape(-1)

    def splat(at: np.ndarray, values: np.ndarray) -> None:   # values 0 where nothing lands
        np.maximum.at(flat, starts[:at.size] + np.clip(at, -1, width).astype(np.int32), values)

    splat(np.rint(x), d)   # every pixel at its nearest partner column (unseen ones carry 0)
    # Pieces: two neighbours of a row, both seen (a seen disparity is >= f·B/max_depth > 1 px),
    # less than FLYING_EDGE_PX apart. Along a piece x rises by 1 - side·Δd, in (0, 2): the
    # piece covers at most 2 integer columns, from ceil(x) on.
    step = d[1:] - d[:-1]
    xl, xr = x[:-1], x[1:]
    piece = (np.abs(step) < np.float32(FLYING_EDGE_PX)) & (d[:-1] > 0) & inner[:-1] & (xr > xl)
    slope = np.zeros(step.size, np.float32)
    np.divide(step, xr - xl, out=slope, where=piece)
    c = np.ceil(xl)
    for _ in range(2):
        values = (c - xl) * slope
        values += d[:-1]
        values *= piece & (c <= xr)
        splat(c, values)
        c += np.float32(1)
    return zbuf[:, 1:-1]


def matchable(disparity: np.ndarray, depth: np.ndarray, partner_depth: np.ndarray | None, fb: float,
              partner_side: int, beyond: np.ndarray | None = None) -> np.ndarray:
    """Where the partner camera sees this camera's point (bool (h, w)): the point is seen here,
    its column in the partner image (u - partner_side·d) is inside that image, and the partner
    sees nothing nearer than depth·0.99 - OCCLUSION_TOLERANCE there: in ``partner_depth`` (its
    render), or, without one, in :func:`partner_disparity` of this camera's disparity, with
    ``beyond`` (this camera's rendered depth past its image border on the partner's side, the
    columns the partner sees and this camera does not) when given."""
    h, w = depth.shape
    u_partner = np.rint(np.arange(w, dtype=np.float32)[None, :] - np.float32(partner_side) * disparity)
    inside = (u_partner >= 0) & (u_partner < w)
    flat = (np.arange(h, dtype=np.int32) * np.int32(w))[:, None] + np.clip(u_partner, 0, w - 1).astype(np.int32)
    limit = depth * np.float32(0.99) - np.float32(OCCLUSION_TOLERANCE)
    if partner_depth is not None:
        seen_there = np.take(partner_depth, flat)
        occluded = (seen_there > 0) & (seen_there < limit)
    else:   # the same test in disparity: nearer than limit <=> a disparity above fb / limit
        source, first = disparity, 0
        if beyond is not None and beyond.shape[1]:
            extra = np.zeros(beyond.shape, np.float32)
            np.divide(np.float32(fb), beyond, out=extra, where=beyond > 0)
            # the partner at +x sees past this image's right border, the one at -x past its left
            source = np.hstack((disparity, extra) if partner_side > 0 else (extra, disparity))
            first = 0 if partner_side > 0 else -beyond.shape[1]
        there = np.take(partner_disparity(source, partner_side, first, w), flat)
        occluded = (there > 0) & (there * limit > np.float32(fb))
    return (depth > 0) & inside & ~occluded


def stereo_depth(depth: np.ndarray, partner_depth: np.ndarray | None, gray: np.ndarray, K: np.ndarray,
                 baseline: float, partner_side: int, rng: np.random.Generator,
                 max_depth: float = d.HEAD_CAMERA.max_depth, noise: np.ndarray | None = None,
                 beyond: np.ndarray | None = None) -> np.ndarray:
    """The stereo depth of one camera of the rectified pair (float32 m, 0 = no measurement).

    ``depth`` is this camera's rendered depth, ``partner_depth`` the other camera's rendered
    depth or None: then the partner's view is reconstructed from ``depth`` and ``beyond`` (this
    camera's render continued past its image border on the partner's side, (h, m) depth;
    :func:`matchable`), and the partner need not be rendered. ``partner_side`` +1 when the
    partner sits at +x of this camera (the left camera's partner, the right one) and -1
    otherwise; ``gray`` this camera's clean image (texture); ``noise`` the frame's unit normal
    (h, w) disparity noise (default: drawn from ``rng``)."""
    h, w = depth.shape
    fb = np.float32(float(K[0, 0]) * baseline)
    seen = depth > 0
    disparity = np.zeros((h, w), np.float32)
    np.divide(fb, depth, out=disparity, where=seen)

    valid = matchable(disparity, depth, partner_depth, fb, partner_side, beyond)

    # Flying pixels: the window straddles a discontinuity and matches a mix of both sides.
    kernel = np.ones((3, 3), np.uint8)
    fore, back = cv2.dilate(disparity, kernel), cv2.erode(disparity, kernel)
    edge = np.flatnonzero((fore - back > FLYING_EDGE_PX) & seen)
    mix = edge[rng.random(edge.size, dtype=np.float32) < FLYING_FRACTION]
    a = rng.random(mix.size, dtype=np.float32)
    b, f = back.reshape(-1)[mix], fore.reshape(-1)[mix]
    disparity.reshape(-1)[mix] = b + a * (f - b)

    # Sub-pixel noise, larger where there is little texture; holes in blobs there.
    low = np.clip(1.0 - _texture(gray) * np.float32(1 / TEXTURE_REFERENCE), 0.0, 1.0)
    sigma_d = np.float32(DEPTH_SIGMA_AT_1M * fb) * (1.0 + np.float32(LOW_TEXTURE_NOISE_GAIN) * low)
    if noise is None:
        noise = rng.standard_normal((h, w), dtype=np.float32)
    correlated = _smooth_field(rng, (h, w), NOISE_CORRELATION_PX)
    disparity += sigma_d * (np.float32(0.5 ** 0.5) * (correlated + noise))
    disparity = np.rint(disparity * np.float32(SUBPIXEL)) * np.float32(1 / SUBPIXEL)
    blobs = _smooth_field(rng, (h, w), HOLE_BLOB_PX)
    # A hole where the unit field falls below the Gaussian quantile of the pixel's hole probability.
    valid &= blobs >= _hole_threshold(low)
    # Dropouts: each pixel with probability DROPOUT_FRACTION (a binomial count at uniform
    # positions; a repeated position, ~0.1 % of them, drops once).
    dropped = rng.integers(0, h * w, rng.binomial(h * w, DROPOUT_FRACTION))
    valid.reshape(-1)[dropped] = False
    valid &= disparity > 0

    out = np.zeros((h, w), np.float32)
    np.divide(fb, disparity, out=out, where=valid)
    out[(out < MIN_DEPTH) | (out > max_depth)] = 0.0
    return out


def _normal_quantile(p: np.ndarray) -> np.ndarray:
    """Standard normal quantile of ``p`` in [0, 0.5] (Tukey's lambda approximation, within
    ~0.01 in probability; -inf at 0)."""
    q = np.float32(4.91) * (np.power(np.maximum(p, 1e-9), 0.14) - np.power(1 - p, 0.14))
    return np.where(p <= 1e-9, np.float32(-np.inf), q).astype(np.float32)


# The hole threshold as a function of the lack of texture, tabulated: low (0..1) in 255 steps,
# the hole probability LOW_TEXTURE_HOLE_FRACTION·low in steps of 1.2e-4.
_HOLE_TABLE = _normal_quantile(np.float32(LOW_TEXTURE_HOLE_FRACTION) * np.arange(256, dtype=np.float32)
                               * np.float32(1 / 255))


def _hole_threshold(low: np.ndarray) -> np.ndarray:
    """``_normal_quantile(LOW_TEXTURE_HOLE_FRACTION * low)`` for ``low`` in [0, 1], from the table."""
    return cv2.LUT(cv2.convertScaleAbs(low, alpha=255), _HOLE_TABLE)
