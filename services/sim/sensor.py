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

Every random draw comes from the scene's seed (services/sim/variation.py): per-scene gains from
``variation_rng(scene, "exposure")``, per-frame noise from ``frame_rng(scene, camera, seq)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from services.sim.variation import strong, variation_rng
from shared.objects.scenes import Scene
from shared.robot import description as d

SENSORS = ("zed2", "ideal")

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


def apply_rgb(rgb: np.ndarray, exposure: Exposure, rng: np.random.Generator) -> np.ndarray:
    """Exposure, white balance, then read + shot noise; uint8 (h, w, 3)."""
    x = rgb.astype(np.float32) * exposure.channel_gains
    np.clip(x, 0.0, 255.0, out=x)
    sigma = np.sqrt(np.float32(READ_NOISE_DN ** 2) + np.float32(SHOT_NOISE_GAIN) * x)
    x += sigma * rng.standard_normal(x.shape, dtype=np.float32)
    np.clip(x, 0.0, 255.0, out=x)
    return np.rint(x).astype(np.uint8)


def _texture(gray: np.ndarray) -> np.ndarray:
    """Mean absolute intensity gradient over the matching window (8-bit units)."""
    gx = cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3)
    magnitude = (np.abs(gx) + np.abs(gy)) * np.float32(1 / 8)
    return cv2.blur(magnitude, (TEXTURE_WINDOW, TEXTURE_WINDOW))


def _smooth_field(rng: np.random.Generator, shape: tuple[int, int], cell: int) -> np.ndarray:
    """Unit-variance Gaussian noise correlated over ~``cell`` px."""
    h, w = shape
    small = rng.standard_normal((max(1, h // cell + 2), max(1, w // cell + 2)), dtype=np.float32)
    big = cv2.resize(small, (w + 2 * cell, h + 2 * cell), interpolation=cv2.INTER_LINEAR)
    big = big[cell:cell + h, cell:cell + w]
    return big * np.float32(1 / 0.68)   # bilinear interpolation shrinks the std to ~0.68


def stereo_depth(depth: np.ndarray, partner_depth: np.ndarray, gray: np.ndarray, K: np.ndarray,
                 baseline: float, partner_side: int, rng: np.random.Generator,
                 max_depth: float = d.HEAD_CAMERA.max_depth) -> np.ndarray:
    """The stereo depth of one camera of the rectified pair (float32 m, 0 = no measurement).

    ``depth`` is this camera's rendered depth, ``partner_depth`` the other camera's,
    ``partner_side`` +1 when the partner sits at +x of this camera (the left camera's partner,
    the right one) and -1 otherwise; ``gray`` this camera's clean image (texture)."""
    h, w = depth.shape
    fb = float(K[0, 0]) * baseline
    seen = depth > 0
    disparity = np.zeros((h, w), np.float32)
    disparity[seen] = np.float32(fb) / depth[seen]

    # Occlusion: the point's column in the partner image, and what the partner sees there.
    cols = np.arange(w, dtype=np.float32)[None, :]
    u_partner = np.rint(cols - partner_side * disparity).astype(np.int32)
    inside = (u_partner >= 0) & (u_partner < w)
    rows = np.broadcast_to(np.arange(h)[:, None], (h, w))
    seen_there = partner_depth[rows, np.clip(u_partner, 0, w - 1)]
    occluded = (seen_there > 0) & (seen_there < depth * np.float32(0.99) - np.float32(OCCLUSION_TOLERANCE))
    valid = seen & inside & ~occluded

    # Flying pixels: the window straddles a discontinuity and matches a mix of both sides.
    kernel = np.ones((3, 3), np.uint8)
    fore, back = cv2.dilate(disparity, kernel), cv2.erode(disparity, kernel)
    edge = (fore - back > FLYING_EDGE_PX) & seen
    mix = edge & (rng.random((h, w), dtype=np.float32) < FLYING_FRACTION)
    a = rng.random((h, w), dtype=np.float32)
    disparity = np.where(mix, back + a * (fore - back), disparity)

    # Sub-pixel noise, larger where there is little texture; holes in blobs there.
    low = np.clip(1.0 - _texture(gray) / np.float32(TEXTURE_REFERENCE), 0.0, 1.0)
    sigma_d = np.float32(DEPTH_SIGMA_AT_1M * fb) * (1.0 + np.float32(LOW_TEXTURE_NOISE_GAIN) * low)
    noise = np.float32(0.5 ** 0.5) * (_smooth_field(rng, (h, w), NOISE_CORRELATION_PX)
                                      + rng.standard_normal((h, w), dtype=np.float32))
    disparity = disparity + sigma_d * noise
    disparity = np.rint(disparity * SUBPIXEL) * np.float32(1 / SUBPIXEL)
    blobs = _smooth_field(rng, (h, w), HOLE_BLOB_PX)
    # A hole where the unit field falls below the Gaussian quantile of the pixel's hole probability.
    valid &= blobs >= _normal_quantile(np.float32(LOW_TEXTURE_HOLE_FRACTION) * low)
    valid &= rng.random((h, w), dtype=np.float32) >= DROPOUT_FRACTION
    valid &= disparity > 0

    out = np.zeros((h, w), np.float32)
    out[valid] = np.float32(fb) / disparity[valid]
    out[(out < MIN_DEPTH) | (out > max_depth)] = 0.0
    return out


def _normal_quantile(p: np.ndarray) -> np.ndarray:
    """Standard normal quantile of ``p`` in [0, 0.5] (Tukey's lambda approximation, within
    ~0.01 in probability; -inf at 0)."""
    q = np.float32(4.91) * (np.power(np.maximum(p, 1e-9), 0.14) - np.power(1 - p, 0.14))
    return np.where(p <= 1e-9, np.float32(-np.inf), q).astype(np.float32)
