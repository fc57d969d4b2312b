"""Synthetic camera frames of the device tips and an OpenCV pattern matcher.

Pixel convention: pixel (row i, column j) has its centre at (x = j, y = i) in pixel units.
Devices move along +x. Every device in the frame has its own rest position (a layout), so
one frame can show an array of stages.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import cv2
import numpy as np
from scipy.special import erf

from .rng import stream

SQRT2 = np.sqrt(2.0)


class VisionError(ValueError):
    """Bad camera or matcher settings."""


@dataclass
class CameraParams:
    """camera_node's parameters (core/params.py: from_schema, which holds the values and their checks)."""

    SCHEMA_NODE: ClassVar[str] = "camera_node"
    SCHEMA_NAMES: ClassVar[dict] = {}

    um_per_px: float
    width_px: int
    height_px: int
    blur_sigma_px: float          # optical blur (Gaussian PSF)
    background_dn: float
    pattern_dn: float             # brightness of the device above the background
    shot_noise_gain: float        # shot-noise variance per DN of signal
    read_noise_dn: float
    jitter_um: float              # scene vibration (std of a common frame offset, x and y)
    score_threshold: float
    travel_min_um: float          # where the matcher looks for a tip along x
    travel_max_um: float
    search_margin_um: float       # extra search margin (x) and lateral window (y)
    drop_rate: float              # fraction of frames lost (never delivered)
    occlusion_rate: float         # fraction of frames with the tips hidden (dust, glare)


@dataclass(frozen=True)
class TipPattern:
    """The device tip as seen from above: a bright paddle with a dark window, in um.

    Coordinates are relative to the tip (x = 0 at the paddle's leading edge).
    """

    paddle: tuple = (-18.0, 0.0, -5.0, 5.0)   # x0, x1, y0, y1
    hole: tuple = (-11.0, -5.0, -2.0, 2.0)

    def extent_um(self):
        x0, x1, y0, y1 = self.paddle
        return x0, x1, y0, y1


def _box_profile(centres_px, a_px, b_px, sigma_px):
    """Box [a, b] blurred by a Gaussian and integrated over each unit pixel: values in [0, 1]."""
    def psi(z):  # antiderivative of the normal CDF
        return z * 0.5 * (1.0 + erf(z / SQRT2)) + np.exp(-0.5 * z * z) / np.sqrt(2 * np.pi)

    lo = centres_px - 0.5
    hi = centres_px + 0.5
    s = sigma_px
    return s * (psi((hi - a_px) / s) - psi((lo - a_px) / s) - psi((hi - b_px) / s) + psi((lo - b_px) / s))


_NORMAL_TABLE = None


def _normal_noise(rng, shape):
    """Standard normal noise, fast: 16-bit uniform indices into a table of normal quantiles."""
    global _NORMAL_TABLE
    if _NORMAL_TABLE is None:
        from scipy.special import ndtri
        _NORMAL_TABLE = ndtri((np.arange(65536) + 0.5) / 65536).astype(np.float32)
    count = int(np.prod(shape))
    return _NORMAL_TABLE[_random_bits(rng, count, np.uint16).reshape(shape)]


def _random_bits(rng, count: int, dtype) -> np.ndarray:
    """count uniform integers of dtype straight from the bit generator (several times faster than bytes())."""
    words = -(-count * np.dtype(dtype).itemsize // 8)
    return rng.bit_generator.random_raw(words).view(dtype)[:count]


def _background_lut(level: float, sigma: float) -> np.ndarray:
    """256 quantiles (i + 0.5) / 256 of round(level + sigma z), z standard normal, clipped to 0..255.

    Sampling it with uniform bytes gives the background's integer grey levels with their
    probabilities resolved to 1/256 (tails beyond 2.9 sigma are cut).
    """
    key = (float(level), float(sigma))
    lut = _BACKGROUND_LUTS.get(key)
    if lut is None:
        from scipy.special import ndtri
        q = ndtri((np.arange(256) + 0.5) / 256)
        lut = np.clip(np.rint(level + sigma * q), 0, 255).astype(np.uint8)
        _BACKGROUND_LUTS[key] = lut
    return lut


_BACKGROUND_LUTS = {}


def array_layout(n_stages: int, params: CameraParams, pattern: TipPattern = TipPattern()):
    """Rest positions (px) of the tip of each device: up to 4 columns, rows as needed."""
    upp = params.um_per_px
    x0, x1, y0, y1 = pattern.extent_um()
    margin = params.search_margin_um
    span_x = ((x1 - x0) + (params.travel_max_um - params.travel_min_um) + 2 * margin) / upp + 12
    span_y = ((y1 - y0) + 2 * margin) / upp + 8
    cols = max(1, min(n_stages, int(params.width_px // span_x)))
    rows = -(-n_stages // cols)
    if rows * span_y > params.height_px or cols == 0:
        raise VisionError(f"{n_stages} devices do not fit a {params.width_px}x{params.height_px} frame "
                          f"({cols} columns x {int(params.height_px // span_y)} rows at most)")
    pitch_x = params.width_px / cols
    pitch_y = params.height_px / rows
    out = np.empty((n_stages, 2))
    for i in range(n_stages):
        c, r = i % cols, i // cols
        left = c * pitch_x + (pitch_x - span_x) / 2 + 6
        out[i, 0] = np.floor(left + (-x0 + margin - params.travel_min_um) / upp)
        out[i, 1] = np.floor(r * pitch_y + pitch_y / 2)
    return out


@dataclass
class Renderer:
    """Renders 8-bit frames of every device tip at its (exposure-averaged) position."""

    params: CameraParams
    rest_px: np.ndarray            # (n, 2) rest positions of the tips in px
    pattern: TipPattern = field(default_factory=TipPattern)

    def __post_init__(self):
        self.rest_px = np.atleast_2d(np.asarray(self.rest_px, dtype=float))

    def _profiles(self, x_um_samples, y_um, cols, rows):
        """Clean device image (len(rows), len(cols)), 0..1, averaged over the exposure positions.

        cols, rows: pixel-centre coordinates relative to the device's rest position (px).
        """
        upp = self.params.um_per_px
        s = self.params.blur_sigma_px
        paddle, hole = self.pattern.paddle, self.pattern.hole
        fy_paddle = _box_profile(rows, (y_um + paddle[2]) / upp, (y_um + paddle[3]) / upp, s)
        fy_hole = _box_profile(rows, (y_um + hole[2]) / upp, (y_um + hole[3]) / upp, s)
        xs = np.asarray(x_um_samples, dtype=float)[:, None]
        c = np.asarray(cols, dtype=float)[None, :]
        fx_paddle = _box_profile(c, (xs + paddle[0]) / upp, (xs + paddle[1]) / upp, s).mean(axis=0)
        fx_hole = _box_profile(c, (xs + hole[0]) / upp, (xs + hole[1]) / upp, s).mean(axis=0)
        return np.outer(fy_paddle, fx_paddle) - np.outer(fy_hole, fx_hole)

    def render(self, exposure_um, rng: np.random.Generator | None = None, noise: bool = True):
        """One frame. exposure_um: (n, M) tip positions over the exposure (um from rest).

        With noise, a scene jitter (common to all devices), shot and read noise are drawn from rng.
        Returns (frame uint8 (H, W), jitter_um (2,)).
        """
        p = self.params
        exposure_um = np.atleast_2d(np.asarray(exposure_um, dtype=float))
        if exposure_um.shape[0] != len(self.rest_px):
            raise VisionError(f"{exposure_um.shape[0]} positions for {len(self.rest_px)} devices")
        upp = p.um_per_px
        if noise and rng is None:
            raise VisionError("a noisy frame needs a random generator")
        jitter = rng.standard_normal(2) * p.jitter_um if (noise and p.jitter_um > 0) else np.zeros(2)
        x0, x1, y0, y1 = self.pattern.extent_um()
        pad = int(np.ceil(4 * p.blur_sigma_px)) + 2
        boxes = []  # (device, rows r0:r1, cols c0:c1) clipped to the frame
        for i, (rx, ry) in enumerate(self.rest_px):
            xs = exposure_um[i] + jitter[0]
            c0 = max(int(np.floor(rx + (xs.min() + x0) / upp)) - pad, 0)
            c1 = min(int(np.ceil(rx + (xs.max() + x1) / upp)) + pad + 1, p.width_px)
            r0 = max(int(np.floor(ry + (jitter[1] + y0) / upp)) - pad, 0)
            r1 = min(int(np.ceil(ry + (jitter[1] + y1) / upp)) + pad + 1, p.height_px)
            if c1 > c0 and r1 > r0:  # else out of view
                boxes.append((i, r0, r1, c0, c1))
        patches = []
        for _, r0, r1, c0, c1 in boxes:
            clean = np.full((r1 - r0, c1 - c0), p.background_dn, dtype=np.float32)
            for j, q0, q1, d0, d1 in boxes:  # every device whose box overlaps this one
                if q0 < r1 and r0 < q1 and d0 < c1 and c0 < d1:
                    rx, ry = self.rest_px[j]
                    prof = self._profiles(exposure_um[j] + jitter[0], jitter[1],
                                          np.arange(c0, c1) - rx, np.arange(r0, r1) - ry)
                    clean += (p.pattern_dn * prof).astype(np.float32)
            patches.append(((r0, r1, c0, c1), clean))
        if not noise:
            frame = np.full((p.height_px, p.width_px), np.uint8(np.clip(np.rint(p.background_dn), 0, 255)))
            for (r0, r1, c0, c1), clean in patches:
                frame[r0:r1, c0:c1] = cv2.convertScaleAbs(np.maximum(clean, 0.0))
            return frame, jitter
        # background: one byte per pixel through the quantile table of its (integer) grey level
        idx = _random_bits(rng, p.height_px * p.width_px, np.uint8).reshape(p.height_px, p.width_px)
        frame = cv2.LUT(idx, _background_lut(p.background_dn, np.sqrt(p.read_noise_dn ** 2 + p.shot_noise_gain * p.background_dn)))
        # devices: signal-dependent shot noise plus read noise, 16-bit normal quantiles
        read2, gain = np.float32(p.read_noise_dn ** 2), np.float32(p.shot_noise_gain)
        for (r0, r1, c0, c1), c in patches:
            noisy = c + np.sqrt(read2 + gain * np.maximum(c, 0)) * _normal_noise(rng, c.shape)
            frame[r0:r1, c0:c1] = cv2.convertScaleAbs(np.maximum(noisy, 0.0))
        return frame, jitter


@dataclass
class MatchResult:
    """Per device: x (um from rest), y (um, lateral), NCC score, accepted flag and a reason if not."""

    x_um: np.ndarray
    y_um: np.ndarray
    score: np.ndarray
    accepted: np.ndarray
    reasons: list


def _parabolic(lm, c, rp):
    den = lm - 2.0 * c + rp
    if den >= 0 or not np.isfinite(den):
        return 0.0
    return float(np.clip(0.5 * (lm - rp) / den, -0.5, 0.5))


@dataclass
class Matcher:
    """cv2.matchTemplate (TM_CCOEFF_NORMED) with a parabolic sub-pixel peak fit, per device."""

    params: CameraParams
    rest_px: np.ndarray
    pattern: TipPattern = field(default_factory=TipPattern)

    def __post_init__(self):
        self.rest_px = np.atleast_2d(np.asarray(self.rest_px, dtype=float))
        p = self.params
        upp = p.um_per_px
        x0, x1, y0, y1 = self.pattern.extent_um()
        pad = int(np.ceil(3 * p.blur_sigma_px)) + 3
        # template pixel (0, 0) sits at offset (tx, ty) px from the tip origin
        self._tx = int(np.floor(x0 / upp)) - pad
        self._ty = int(np.floor(y0 / upp)) - pad
        w = int(np.ceil(x1 / upp)) + pad - self._tx + 1
        h = int(np.ceil(y1 / upp)) + pad - self._ty + 1
        cols = np.arange(w) + self._tx
        rows = np.arange(h) + self._ty
        r = Renderer(p, np.zeros((1, 2)), self.pattern)
        self.template = (p.background_dn + p.pattern_dn * r._profiles([0.0], 0.0, cols, rows)).astype(np.float32)

    def match(self, frame: np.ndarray, expected_um=None, search_radius_um=None) -> MatchResult:
        """Find every device in frame. expected_um (n,) and search_radius_um narrow the x window."""
        p = self.params
        if frame.ndim != 2:
            raise VisionError(f"expected a mono frame, got shape {frame.shape}")
        n = len(self.rest_px)
        upp = p.um_per_px
        th, tw = self.template.shape
        out = MatchResult(np.full(n, np.nan), np.full(n, np.nan), np.zeros(n), np.zeros(n, bool), [""] * n)
        m_px = p.search_margin_um / upp
        for i, (rx, ry) in enumerate(self.rest_px):
            lo_um, hi_um = p.travel_min_um, p.travel_max_um
            if expected_um is not None and search_radius_um is not None:
                lo_um = max(lo_um, expected_um[i] - search_radius_um)
                hi_um = min(hi_um, expected_um[i] + search_radius_um)
            # range of template top-left positions to search
            lx0 = int(np.floor(rx + lo_um / upp - m_px)) + self._tx
            lx1 = int(np.ceil(rx + hi_um / upp + m_px)) + self._tx
            ly0 = int(np.floor(ry - m_px)) + self._ty
            ly1 = int(np.ceil(ry + m_px)) + self._ty
            lx0, ly0 = max(lx0, 0), max(ly0, 0)
            lx1 = min(lx1, frame.shape[1] - tw)
            ly1 = min(ly1, frame.shape[0] - th)
            if lx1 - lx0 < 2 or ly1 - ly0 < 2:
                out.reasons[i] = "search window outside the frame"
                continue
            window = frame[ly0:ly1 + th, lx0:lx1 + tw].astype(np.float32)
            if float(window.std()) < 1e-3:
                out.reasons[i] = "blank search window"
                continue
            res = cv2.matchTemplate(window, self.template, cv2.TM_CCOEFF_NORMED)
            res = np.nan_to_num(res, nan=-1.0, posinf=-1.0, neginf=-1.0)
            _, score, _, (bx, by) = cv2.minMaxLoc(res)
            out.score[i] = score
            if score < p.score_threshold:
                out.reasons[i] = f"score {score:.3f} below threshold {p.score_threshold}"
                continue
            if bx in (0, res.shape[1] - 1) or by in (0, res.shape[0] - 1):
                out.reasons[i] = "peak on the edge of the search window"
                continue
            dx = _parabolic(res[by, bx - 1], res[by, bx], res[by, bx + 1])
            dy = _parabolic(res[by - 1, bx], res[by, bx], res[by + 1, bx])
            out.x_um[i] = (lx0 + bx + dx - self._tx - rx) * upp
            out.y_um[i] = (ly0 + by + dy - self._ty - ry) * upp
            out.accepted[i] = True
        return out


@dataclass
class Camera:
    """Renderer + matcher for one camera watching n devices; frame noise from (seed, trial, frame)."""

    params: CameraParams
    n_stages: int = 1
    seed: int = 0
    render_noise: bool = True

    def __post_init__(self):
        self.rest_px = array_layout(self.n_stages, self.params)
        self.renderer = Renderer(self.params, self.rest_px)
        self.matcher = Matcher(self.params, self.rest_px)

    @staticmethod
    def _key(trial, frame_index, attempt):
        # a repeated trial (attempt > 1) sees new noise and new faults
        return (trial, frame_index) if attempt == 1 else (trial, frame_index, attempt)

    def frame(self, exposure_um, trial: int, frame_index: int, attempt: int = 1):
        rng = stream(self.seed, "camera", *self._key(trial, frame_index, attempt))
        img = self.renderer.render(exposure_um, rng, noise=self.render_noise)[0]
        if self.occluded(trial, frame_index, attempt):
            self._occlude(img, np.atleast_2d(exposure_um), rng)
        return img

    def _faults(self, trial, frame_index, attempt):
        return stream(self.seed, "camera-faults", *self._key(trial, frame_index, attempt)).random(2)

    def dropped(self, trial: int, frame_index: int, attempt: int = 1) -> bool:
        return bool(self._faults(trial, frame_index, attempt)[0] < self.params.drop_rate)

    def occluded(self, trial: int, frame_index: int, attempt: int = 1) -> bool:
        return bool(self._faults(trial, frame_index, attempt)[1] < self.params.occlusion_rate)

    def _occlude(self, img, exposure_um, rng):
        """Cover every tip with a flat, noisy blob at background level (the matcher must reject it)."""
        p = self.params
        x0, x1, y0, y1 = TipPattern().extent_um()
        for (rx, ry), xs in zip(self.rest_px, exposure_um):
            c0 = max(int(rx + (xs.min() + x0) / p.um_per_px) - 12, 0)
            c1 = min(int(rx + (xs.max() + x1) / p.um_per_px) + 12, p.width_px)
            r0 = max(int(ry + y0 / p.um_per_px) - 12, 0)
            r1 = min(int(ry + y1 / p.um_per_px) + 12, p.height_px)
            patch = p.background_dn + 4.0 * rng.standard_normal((r1 - r0, c1 - c0))
            img[r0:r1, c0:c1] = np.clip(np.rint(patch), 0, 255).astype(np.uint8)

    def measure(self, exposure_um, trial: int, frame_index: int, attempt: int = 1):
        """Render and match one frame. Returns (frame, MatchResult), or (None, None) for a lost frame."""
        if self.dropped(trial, frame_index, attempt):
            return None, None
        img = self.frame(exposure_um, trial, frame_index, attempt)
        return img, self.matcher.match(img)
