"""Synthetic camera frames of the device tips and an OpenCV pattern matcher.

Pixel convention: pixel (row i, column j) has its centre at (x = j, y = i) in pixel units.
Devices move along +x. Every device in the frame has its own rest position (a layout), so
one frame can show an array of stages.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from itertools import accumulate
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


def _psi_exact(z):
    """Antiderivative of the normal CDF."""
    return z * 0.5 * (1.0 + erf(z / SQRT2)) + np.exp(-0.5 * z * z) / np.sqrt(2 * np.pi)


# erf(z / sqrt 2) is exactly +-1 in double precision for |z| >= this (checked on a dense grid in the tests)
_ERF_SATURATED_Z = 8.5


def _psi(z):
    """_psi_exact(z), bit for bit, with erf evaluated only where it is not saturated at +-1."""
    z = np.asarray(z, dtype=float)
    e = np.sign(z, out=np.empty_like(z))
    near = np.abs(z) < _ERF_SATURATED_Z
    e[near] = erf(z[near] / SQRT2)
    e += 1.0
    out = z * 0.5
    out *= e
    out += np.exp(-0.5 * z * z) / np.sqrt(2 * np.pi)
    return out


def _clip(a, lo, hi):
    """np.clip(a, lo, hi)'s numbers by its own rule (the upper bound wins), without its set-up: a few us a
    call on the small arrays of a frame."""
    return np.minimum(np.maximum(a, lo), hi)


def _box_profile(centres_px, a_px, b_px, sigma_px):
    """Box [a, b] blurred by a Gaussian and integrated over each unit pixel: values in [0, 1]."""
    return _box_profiles(centres_px, [(a_px, b_px)], sigma_px)[0]


def _box_profiles(centres_px, boxes, sigma_px) -> list:
    """_box_profile of each box [a, b] of boxes (edges that broadcast with centres_px to one shape for all),
    with the antiderivative of every box evaluated in one call."""
    lo = centres_px - 0.5
    hi = centres_px + 0.5
    s = sigma_px
    p = _psi(np.stack([t for a, b in boxes for t in ((hi - a) / s, (lo - a) / s, (hi - b) / s, (lo - b) / s)]))
    return [s * (p[i] - p[i + 1] - p[i + 2] + p[i + 3]) for i in range(0, 4 * len(boxes), 4)]


def _box_profiles_grid(first_col, rest, boxes_px, sigma_px, width):
    """_box_profile of the columns first_col + k - rest (k = 0..width-1), for many devices, samples and boxes.

    first_col, rest: (m,) integer pixel columns; boxes_px: [(a, b)], each edge (m, M) relative to rest (px).
    Returns (m, len(boxes_px), M, width). Neighbouring pixels share an edge, and the antiderivative is
    evaluated in full only within 9 sigma of an edge: elsewhere it is z (right of the edge) or, left of it,
    0 in place of a term below 1e-18 that no 8-bit frame can show.
    """
    s = sigma_px
    e = np.stack([edge for box in boxes_px for edge in box], axis=1)        # (m, 2 boxes, M)
    m, n_edges, n_samples = e.shape
    edges = ((first_col[:, None] + np.arange(width + 1)) - rest[:, None]) - 0.5           # (m, width + 1)
    z = edges[:, None, None, :] - e[:, :, :, None]
    z /= s
    span = int(np.ceil(2 * _ERF_SATURATED_Z * s)) + 3
    if width + 1 <= span:
        psi = _psi(z)
    else:
        k0 = np.floor(e - _ERF_SATURATED_Z * s - edges[:, :1, None]).astype(np.int64) - 1
        k0 = _clip(k0, 0, width + 1 - span)[..., None] + np.arange(span)   # (m, edges, M, span)
        k0 += (np.arange(m * n_edges * n_samples) * (width + 1)).reshape(m, n_edges, n_samples, 1)
        k0 = k0.reshape(-1)
        near = z.reshape(-1)[k0]          # the z within 9 sigma of each edge
        psi = np.maximum(z, 0.0, out=z)
        psi.reshape(-1)[k0] = _psi_exact(near)
    pa, pb = psi[:, 0::2], psi[:, 1::2]
    out = pa[..., 1:] - pa[..., :-1]
    out -= pb[..., 1:]
    out += pb[..., :-1]
    out *= s
    return out


_NORMAL_TABLE = None


def _normal_table():
    global _NORMAL_TABLE
    if _NORMAL_TABLE is None:
        from scipy.special import ndtri
        _NORMAL_TABLE = ndtri((np.arange(65536) + 0.5) / 65536).astype(np.float32)
    return _NORMAL_TABLE


def _normal_noise(rng, shape):
    """Standard normal noise, fast: 16-bit uniform indices into a table of normal quantiles."""
    count = int(np.prod(shape))
    return _normal_table()[_random_bits(rng, count, np.uint16).reshape(shape)]


def _random_bits(rng, count: int, dtype) -> np.ndarray:
    """count uniform integers of dtype straight from the bit generator (several times faster than bytes())."""
    words = -(-count * np.dtype(dtype).itemsize // 8)
    return rng.bit_generator.random_raw(words).view(dtype)[:count]


def _background_rows(rng, height: int, width: int, rows, lut) -> np.ndarray:
    """The background of a (height, width) frame in the row spans rows only, 0 elsewhere: the bytes that
    _random_bits(rng, height * width) would give there, with rng left where that call leaves it (for a
    generator that holds back no 32-bit half of a word, which Renderer.render checks)."""
    frame = np.zeros((height, width), np.uint8)
    flat = frame.reshape(-1)
    bits, done = rng.bit_generator, 0      # 64-bit words of the stream used so far
    for b0, b1 in _word_spans(rows, height, width):
        w0, w1 = b0 // 8, -(-b1 // 8)
        if w0 > done:
            bits.advance(w0 - done)
        flat[b0:b1] = bits.random_raw(w1 - w0).view(np.uint8)[b0 - 8 * w0:b1 - 8 * w0]
        cv2.LUT(flat[b0:b1], lut, dst=flat[b0:b1])
        done = w1
    total = -(-height * width // 8)
    if total > done:
        bits.advance(total - done)
    return frame


def _word_spans(rows, height: int, width: int) -> list:
    """Row spans as byte spans of the frame, sorted, and merged where they share a 64-bit word."""
    spans = sorted((max(int(r0), 0) * width, min(int(r1), height) * width) for r0, r1 in rows)
    out = []
    for b0, b1 in spans:
        if b1 <= b0:
            continue
        if out and b0 // 8 < -(-out[-1][1] // 8):
            out[-1][1] = max(out[-1][1], b1)
        else:
            out.append([b0, b1])
    return out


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
    batched: bool = True           # every device in one evaluation (False: device by device, the same pixels)

    def __post_init__(self):
        self.rest_px = np.atleast_2d(np.asarray(self.rest_px, dtype=float))
        self._integer_rest = bool(np.all(self.rest_px == np.floor(self.rest_px)))
        self._work = {}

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

    def render(self, exposure_um, rng: np.random.Generator | None = None, noise: bool = True, rows=None):
        """One frame. exposure_um: (n, M) tip positions over the exposure (um from rest).

        With noise, a scene jitter (common to all devices), shot and read noise are drawn from rng.
        rows: optional spans [(r0, r1)] of frame rows whose background is wanted (a matcher's windows);
        the background elsewhere is left 0, the devices are drawn in full, and every pixel that is drawn
        is the same, bit for bit, as in the whole frame: the random stream is advanced past the rest.
        Returns (frame uint8 (H, W), jitter_um (2,)).
        """
        p = self.params
        exposure_um = np.atleast_2d(np.asarray(exposure_um, dtype=float))
        if exposure_um.shape[0] != len(self.rest_px):
            raise VisionError(f"{exposure_um.shape[0]} positions for {len(self.rest_px)} devices")
        if not np.isfinite(exposure_um).all():
            raise VisionError("exposure positions must be finite")
        if noise and rng is None:
            raise VisionError("a noisy frame needs a random generator")
        jitter = rng.standard_normal(2) * p.jitter_um if (noise and p.jitter_um > 0) else np.zeros(2)
        boxes = self._boxes(exposure_um, jitter)
        if noise:
            # background: one byte per pixel through the quantile table of its (integer) grey level
            sigma = np.sqrt(p.read_noise_dn ** 2 + p.shot_noise_gain * p.background_dn)
            lut = _background_lut(p.background_dn, sigma)
            # advance() drops a 32-bit draw the generator holds back: then the whole frame, to leave rng alike
            if rows is None or rng.bit_generator.state.get("has_uint32"):
                frame = _random_bits(rng, p.height_px * p.width_px, np.uint8).reshape(p.height_px, p.width_px)
                cv2.LUT(frame, lut, dst=frame)
            else:
                frame = _background_rows(rng, p.height_px, p.width_px, rows, lut)
        else:
            frame = np.full((p.height_px, p.width_px), np.uint8(np.clip(np.rint(p.background_dn), 0, 255)))
        if len(boxes) == 0:
            return frame, jitter
        if not self.batched or _overlapping(boxes):
            self._render_one_by_one(frame, exposure_um, jitter, boxes, rng if noise else None)
        else:
            self._render_batched(frame, exposure_um, jitter, boxes, rng if noise else None)
        return frame, jitter

    def _boxes(self, exposure_um, jitter):
        """(m, 5) int rows (device, r0, r1, c0, c1): the pixels each visible device touches, in the frame."""
        p = self.params
        upp = p.um_per_px
        x0, x1, y0, y1 = self.pattern.extent_um()
        pad = int(np.ceil(4 * p.blur_sigma_px)) + 2
        xs = exposure_um + jitter[0]
        rx, ry = self.rest_px[:, 0], self.rest_px[:, 1]
        c0 = np.maximum(np.floor(rx + (xs.min(axis=1) + x0) / upp).astype(np.int64) - pad, 0)
        c1 = np.minimum(np.ceil(rx + (xs.max(axis=1) + x1) / upp).astype(np.int64) + pad + 1, p.width_px)
        r0 = np.maximum(np.floor(ry + (jitter[1] + y0) / upp).astype(np.int64) - pad, 0)
        r1 = np.minimum(np.ceil(ry + (jitter[1] + y1) / upp).astype(np.int64) + pad + 1, p.height_px)
        boxes = np.stack([np.arange(len(rx)), r0, r1, c0, c1], axis=1)
        return boxes[(c1 > c0) & (r1 > r0)]  # the others are out of view

    def _render_one_by_one(self, frame, exposure_um, jitter, boxes, rng):
        """Each box holds every device whose box overlaps it; the boxes are drawn, noise and all, in order."""
        p = self.params
        patches = []
        for _, r0, r1, c0, c1 in boxes.tolist():
            clean = np.full((r1 - r0, c1 - c0), p.background_dn, dtype=np.float32)
            for j, q0, q1, d0, d1 in boxes.tolist():  # every device whose box overlaps this one
                if q0 < r1 and r0 < q1 and d0 < c1 and c0 < d1:
                    rx, ry = self.rest_px[j]
                    prof = self._profiles(exposure_um[j] + jitter[0], jitter[1],
                                          np.arange(c0, c1) - rx, np.arange(r0, r1) - ry)
                    clean += (p.pattern_dn * prof).astype(np.float32)
            patches.append(((r0, r1, c0, c1), clean))
        read2, gain = np.float32(p.read_noise_dn ** 2), np.float32(p.shot_noise_gain)
        for (r0, r1, c0, c1), c in patches:
            if rng is not None:  # signal-dependent shot noise plus read noise, 16-bit normal quantiles
                c = c + np.sqrt(read2 + gain * np.maximum(c, 0)) * _normal_noise(rng, c.shape)
            frame[r0:r1, c0:c1] = cv2.convertScaleAbs(np.maximum(c, 0.0))

    def _render_batched(self, frame, exposure_um, jitter, boxes, rng, group=32):
        """The same pixels, bit for bit, as _render_one_by_one for boxes that do not overlap: the profiles
        of every device in one evaluation, the patches in groups of devices padded to the largest box."""
        p = self.params
        upp, s = p.um_per_px, p.blur_sigma_px
        paddle, hole = self.pattern.paddle, self.pattern.hole
        dev, r0, r1, c0, c1 = boxes.T
        rx, ry = self.rest_px[dev, 0], self.rest_px[dev, 1]
        h, w = int((r1 - r0).max()), int((c1 - c0).max())
        y_um = jitter[1]
        # rows relative to the rest position: the same for every device unless a box is cut by the frame
        if self._integer_rest:
            d = r0 - ry
            # np.unique's (offsets, inverse), without its sort where every box has the same offset
            offsets, which = (d[:1], np.zeros(len(d), np.int64)) if (d == d[0]).all() else \
                np.unique(d, return_inverse=True)
            rows = offsets[:, None] + np.arange(h)
        else:
            rows, which = (r0[:, None] + np.arange(h)) - ry[:, None], np.arange(len(dev))
        y_boxes = [((y_um + paddle[2]) / upp, (y_um + paddle[3]) / upp),
                   ((y_um + hole[2]) / upp, (y_um + hole[3]) / upp)]
        fy_paddle, fy_hole = (f[which] for f in _box_profiles(rows, y_boxes, s))
        xs = exposure_um[dev] + jitter[0]          # (m, M)

        def fx_of(g0, g1):  # (g1 - g0, 2 boxes, w): the x profiles, paddle and hole, exposure-averaged
            x = xs[g0:g1]
            edges = [((x + paddle[0]) / upp, (x + paddle[1]) / upp), ((x + hole[0]) / upp, (x + hole[1]) / upp)]
            if self._integer_rest:
                f = _box_profiles_grid(c0[g0:g1], rx[g0:g1].astype(np.int64), edges, s, w)
            else:
                cols = ((c0[g0:g1, None] + np.arange(w)) - rx[g0:g1, None])[:, None, :]
                f = np.stack([_box_profile(cols, a[:, :, None], b[:, :, None], s) for a, b in edges], axis=1)
            return _mean_over_samples(f, axis=2)
        box_list = boxes.tolist()
        if rng is not None:  # each patch's noise: a whole number of 64-bit words, in device order
            counts = [(b[2] - b[1]) * (b[4] - b[3]) for b in box_list]
            words = [-(-n * 2 // 8) for n in counts]
            raw = rng.bit_generator.random_raw(sum(words))
            starts = list(accumulate(words, initial=0))
            read2, gain = np.float32(p.read_noise_dn ** 2), np.float32(p.shot_noise_gain)
            table = _normal_table()
        for g0 in range(0, len(box_list), group):
            g1 = min(g0 + group, len(box_list))
            shape = (g1 - g0, h, w)
            fx = fx_of(g0, g1)  # by groups of devices, as the rest: the work arrays stay in the cache
            prof = np.multiply(fy_paddle[g0:g1, :, None], fx[:, 0, None, :], out=self._buf("prof", shape))
            prof -= np.multiply(fy_hole[g0:g1, :, None], fx[:, 1, None, :], out=self._buf("hole", shape))
            clean = np.multiply(prof, p.pattern_dn, out=self._buf("clean", shape, np.float32), casting="unsafe")
            clean += np.float32(p.background_dn)
            if rng is not None:
                idx = self._buf("idx", shape, np.uint16)
                for j in range(g0, g1):
                    _, a0, a1, b0, b1 = box_list[j]
                    idx[j - g0, :a1 - a0, :b1 - b0] = raw[starts[j]:starts[j + 1]].view(np.uint16)[:counts[j]].reshape(
                        a1 - a0, b1 - b0)
                sd = np.maximum(clean, 0, out=self._buf("sd", shape, np.float32))
                sd *= gain
                sd += read2
                np.sqrt(sd, out=sd)
                sd *= np.take(table, idx, out=self._buf("z", shape, np.float32), mode="clip")
                sd += clean
                clean = sd
            np.maximum(clean, 0.0, out=clean)
            out = cv2.convertScaleAbs(clean.reshape(-1, w), dst=self._buf("out", ((g1 - g0) * h, w), np.uint8))
            out = out.reshape(shape)
            for j in range(g0, g1):
                _, a0, a1, b0, b1 = box_list[j]
                frame[a0:a1, b0:b1] = out[j - g0, :a1 - a0, :b1 - b0]

    def _buf(self, name, shape, dtype=np.float64):
        """A work array kept from frame to frame (frames of one camera mostly have the same boxes)."""
        b = self._work.get(name)
        if b is None or b.shape != shape or b.dtype != dtype:
            b = self._work[name] = np.empty(shape, dtype)
        return b


def _mean_over_samples(a, axis):
    """a.mean(axis) with the samples added in order, as the mean over axis 0 of one device's (M, cols)."""
    axis %= a.ndim
    lead = (slice(None),) * axis   # a[lead + (i,)]: sample i, without np.moveaxis's cost
    acc = a[lead + (0,)].copy()
    for i in range(1, a.shape[axis]):
        acc += a[lead + (i,)]
    acc /= a.shape[axis]
    return acc


def _overlapping(boxes) -> bool:
    """Whether any two boxes (device, r0, r1, c0, c1) share a pixel."""
    if len(boxes) < 2:
        return False
    _, r0, r1, c0, c1 = boxes.T
    ov = ((r0[:, None] < r1[None, :]) & (r0[None, :] < r1[:, None])
          & (c0[:, None] < c1[None, :]) & (c0[None, :] < c1[:, None]))
    return int(ov.sum()) > len(boxes)


@dataclass
class MatchResult:
    """Per device: x (um from rest), y (um, lateral), NCC score, accepted flag and a reason if not.

    near: the position was found in a small window: around the prediction, or around it moved by the shift
    of the first device missed there (see Matcher); else over the whole travel or in the full window.
    """

    x_um: np.ndarray
    y_um: np.ndarray
    score: np.ndarray
    accepted: np.ndarray
    reasons: list
    near: np.ndarray | None = None

    def __post_init__(self):
        if self.near is None:
            self.near = np.zeros(len(self.x_um), bool)


def _parabolic(lm, c, rp):
    den = lm - 2.0 * c + rp
    if den >= 0 or not np.isfinite(den):
        return 0.0
    return float(np.clip(0.5 * (lm - rp) / den, -0.5, 0.5))


def _parabolic_many(lm, c, rp):
    """_parabolic for arrays."""
    den = lm - 2.0 * c + rp
    ok = (den < 0) & np.isfinite(den)
    return np.where(ok, _clip(0.5 * (lm - rp) / np.where(ok, den, -1.0), -0.5, 0.5), 0.0)


# OpenBLAS runs a matrix product on several threads above m*n*k = 2^18; on shared cores, next to the
# threads of a ROS executor, its spinning workers cost far more than they save: the products below
# are cut into pieces under that size
_BLAS_ONE_THREAD = 2 ** 18


class _NearSearch:
    """Normalized cross-correlation (TM_CCOEFF_NORMED) of the template over small windows of many devices
    at once. The zero-mean template has rank 3 (paddle, hole and mean), so the correlation is three
    separable passes, each matrix products over all windows; the window sums come from one integral image.
    """

    def __init__(self, template: np.ndarray, nx: int, ny: int):
        t = template.astype(np.float64)
        tz = t - t.mean()
        u, s, vt = np.linalg.svd(tz)
        rank = int(np.sum(s > s[0] * 1e-6))
        th, tw = t.shape
        self.nx, self.ny, self.th, self.tw = nx, ny, th, tw
        self.h, self.w = ny + th - 1, nx + tw - 1
        cols = np.zeros((rank, ny, self.h), np.float32)
        for k in range(rank):
            for y in range(ny):
                cols[k, y, y:y + th] = u[:, k] * s[k]
        self.cols = cols.reshape(rank * ny, self.h)
        # the row pass in blocks of output columns: the same band of the Toeplitz matrix for every block
        self.block = max(1, min(nx, int((np.sqrt((tw - 1) ** 2 + 4 * _BLAS_ONE_THREAD / ny) - (tw - 1)) / 2)))
        bw = self.block
        self.band = np.zeros((rank, bw + tw - 1, bw), np.float32)
        for k in range(rank):
            for x in range(bw):
                self.band[k, x:x + tw, x] = vt[k]
        self.col_block = max(1, _BLAS_ONE_THREAD // (rank * ny * self.h))
        self.rank = rank
        self.norm = float(np.sqrt(np.sum(tz * tz)))
        self.count = th * tw

    def ncc(self, windows: np.ndarray) -> np.ndarray:
        """windows (m, h, w) uint8 -> NCC (m, ny, nx), with OpenCV's rule for a near-zero denominator."""
        m = len(windows)
        win = windows.astype(np.float32)
        y = np.empty((m, self.rank * self.ny, self.w), np.float32)
        for c0 in range(0, self.w, self.col_block):
            np.matmul(self.cols, win[:, :, c0:c0 + self.col_block], out=y[:, :, c0:c0 + self.col_block])
        y = y.reshape(m, self.rank, self.ny, self.w)
        num = np.zeros((m, self.ny, self.nx), np.float32)
        for x0 in range(0, self.nx, self.block):
            bw = min(self.block, self.nx - x0)
            for k in range(self.rank):
                num[:, :, x0:x0 + bw] += y[:, k, :, x0:x0 + bw + self.tw - 1] @ self.band[k, :bw + self.tw - 1, :bw]
        # exact integer sums (the 64-bit float sum is much slower in OpenCV than the 32-bit integer one)
        sdepth = cv2.CV_32S if m * self.h * self.w * 255 < 2 ** 31 else cv2.CV_64F
        s1, s2 = cv2.integral2(windows.reshape(m * self.h, self.w), sdepth=sdepth, sqdepth=cv2.CV_64F)
        th, tw, nx, ny = self.th, self.tw, self.nx, self.ny

        def box(ii):
            # the rows of every position's top and bottom edge, window by window, as views of ii (window j's
            # row r: ii[j h + r] and ii[j h + th + r]; th + ny - 1 = h, so the last is ii[m h])
            r0, c0 = ii.strides
            shape, strides = (m, ny, ii.shape[1]), (self.h * r0, r0, c0)
            top = np.ndarray(shape, ii.dtype, buffer=ii, strides=strides)
            bottom = np.ndarray(shape, ii.dtype, buffer=ii, offset=th * r0, strides=strides)
            return bottom[..., tw:tw + nx] - bottom[..., :nx] - top[..., tw:tw + nx] + top[..., :nx]

        # the 32-bit sums stay exact (every partial sum lies within +-2^31, see sdepth) and so do their 64-bit floats
        w1, w2 = box(s1).astype(np.float64), box(s2)
        t = np.sqrt(np.maximum(w2 - w1 * w1 / self.count, 0.0)) * self.norm
        num = num.astype(np.float64)
        out = np.zeros_like(num)
        size = np.abs(num)
        inside = size < t
        np.divide(num, t, out=out, where=inside)
        near_one = ~inside & (size < t * 1.125)
        np.copyto(out, np.sign(num), where=near_one)
        return out


_NEAR_SEARCHES = {}


def _near_search(template: np.ndarray, nx: int, ny: int) -> _NearSearch:
    """One _NearSearch per template and window size in a process (a camera made anew reuses it)."""
    key = (template.shape, template.tobytes(), nx, ny)
    ns = _NEAR_SEARCHES.get(key)
    if ns is None:
        if len(_NEAR_SEARCHES) >= 32:
            _NEAR_SEARCHES.clear()
        ns = _NEAR_SEARCHES[key] = _NearSearch(template, nx, ny)
    return ns


@dataclass
class Matcher:
    """cv2.matchTemplate (TM_CCOEFF_NORMED) with a parabolic sub-pixel peak fit, per device.

    With a prediction, each device is first looked for within near_radius_um (x) and near_radius_y_um (y)
    of its predicted position; a device whose score there is low, or whose peak lies on the edge of that
    window, is looked for over the whole x travel at the predicted y, and then in the full window. Of two or
    more devices missed near their predictions, only the first is looked for over the whole travel at once:
    the others are looked for near their predictions moved by as much as that one's was off (devices of
    one camera mostly move alike), and only those still missed over the whole travel.
    """

    params: CameraParams
    rest_px: np.ndarray
    pattern: TipPattern = field(default_factory=TipPattern)
    near_radius_um: float = 5.0      # bound on the move from the predicted position, x
    near_radius_y_um: float = 1.5    # and y (scene jitter)
    near_min_score: float = 0.7      # a peak found near the prediction counts only from this score on
    cut: "CutTemplate | None" = None  # a template cut from a camera's frame (else the synthetic tip's)

    def __post_init__(self):
        if not (self.near_radius_um > 0 and self.near_radius_y_um > 0 and 0 < self.near_min_score < 1):
            raise VisionError("near_radius_um, near_radius_y_um must be > 0 and near_min_score in (0, 1)")
        self.rest_px = np.atleast_2d(np.asarray(self.rest_px, dtype=float))
        p = self.params
        upp = p.um_per_px
        if self.cut is not None:
            self._use_cut()
        else:
            self._synthetic_template()
        self._half = (int(np.ceil(self.near_radius_um / upp)) + 2, int(np.ceil(self.near_radius_y_um / upp)) + 2)
        self._near = _near_search(self.template, 2 * self._half[0] + 1, 2 * self._half[1] + 1)
        self._wide = None
        self._windows, self._rows = {}, {}

    def _use_cut(self):
        """The cut template; its top-left pixel is the origin, and rest_px says where it sits at rest."""
        self.template = self.cut.template
        self._tx = self._ty = 0

    def _synthetic_template(self):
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

    def full_windows(self, shape) -> np.ndarray:
        """(n, 4) int: lx0, lx1, ly0, ly1, the range of template top-left positions searched per device."""
        win = self._windows.get(shape)
        if win is None:
            p = self.params
            upp = p.um_per_px
            th, tw = self.template.shape
            m_px = p.search_margin_um / upp
            rx, ry = self.rest_px[:, 0], self.rest_px[:, 1]
            lx0 = np.floor(rx + p.travel_min_um / upp - m_px).astype(np.int64) + self._tx
            lx1 = np.ceil(rx + p.travel_max_um / upp + m_px).astype(np.int64) + self._tx
            ly0 = np.floor(ry - m_px).astype(np.int64) + self._ty
            ly1 = np.ceil(ry + m_px).astype(np.int64) + self._ty
            win = np.stack([np.maximum(lx0, 0), np.minimum(lx1, shape[1] - tw),
                            np.maximum(ly0, 0), np.minimum(ly1, shape[0] - th)], axis=1)
            self._windows[shape] = win
        return win

    def rows_read(self, shape) -> list:
        """Row spans [(r0, r1)] of a frame of this shape that match reads: each device's full window
        (the windows near a prediction lie inside it)."""
        spans = self._rows.get(shape)
        if spans is None:
            th = self.template.shape[0]
            spans = self._rows[shape] = [(y0, y1 + th) for y0, y1 in self.full_windows(shape)[:, 2:4].tolist()]
        return spans

    def match(self, frame: np.ndarray, predicted_um=None) -> MatchResult:
        """Find every device in frame. predicted_um: optional (n,) x or (n, 2) x, y positions (um from rest,
        NaN for none) to search near first."""
        if frame.ndim != 2:
            raise VisionError(f"expected a mono frame, got shape {frame.shape}")
        n = len(self.rest_px)
        out = MatchResult(np.full(n, np.nan), np.full(n, np.nan), np.zeros(n), np.zeros(n, bool), [""] * n)
        windows = self.full_windows(frame.shape)
        todo = range(n)
        if predicted_um is not None and frame.dtype == np.uint8:
            pred = np.asarray(predicted_um, dtype=float)
            if pred.ndim == 1:
                pred = np.stack([pred, np.zeros(n)], axis=1)
            if pred.shape != (n, 2):
                raise VisionError(f"prediction of shape {pred.shape} for {n} devices")
            self._match_near(frame, pred, windows, out)
            todo = np.flatnonzero(~out.accepted)
        for i in todo:
            self._match_full(frame, i, windows[i], out)
        return out

    def _match_near(self, frame, pred, windows, out):
        """Small windows around the predictions (moved by the first missed device's shift for the others
        missed, see the class), then the whole travel in x at the predicted y for the devices still missed.
        Marks what it finds; the rest is left to _match_full."""
        ns, wide = self._near, self._wide_search(windows)
        ok = np.isfinite(pred).all(axis=1)
        fits_y = windows[:, 3] - windows[:, 2] + 1 >= ns.ny
        span = windows[:, 1] - windows[:, 0] + 1
        idx = np.flatnonzero(ok & fits_y & (span >= ns.nx))
        cx, cy = self._near_origin(pred[idx], idx, windows)
        found = self._match_windows(ns, frame, idx, cx, cy, out)
        out.near[idx[found]] = True
        can_wide = ok & fits_y & (span >= wide.nx)
        missed = idx[~found]
        if len(missed) > 1 and can_wide[missed[0]]:
            lead, rest = missed[:1], missed[1:]
            can_wide[lead] = False  # looked for over the whole travel here, not again below
            lead_cy = self._near_origin(pred[lead], lead, windows)[1]
            if self._match_windows(wide, frame, lead, windows[lead, 0], lead_cy, out)[0]:
                shift = np.array([out.x_um[lead[0]], out.y_um[lead[0]]]) - pred[lead[0]]
                cx, cy = self._near_origin(pred[rest] + shift, rest, windows)
                out.near[rest[self._match_windows(ns, frame, rest, cx, cy, out)]] = True
        idx = np.flatnonzero(can_wide & ~out.accepted)
        if len(idx):
            self._match_windows(wide, frame, idx, windows[idx, 0], self._near_origin(pred[idx], idx, windows)[1], out)

    def _near_origin(self, pred, idx, windows):
        """(cx, cy): the first template positions of the small windows centred on pred (m, 2 um) of devices
        idx, inside their full windows (cy is also the row of the whole-travel search at that y)."""
        upp = self.params.um_per_px
        (hx, hy), ns, win = self._half, self._near, windows[idx]
        cx = np.rint(self.rest_px[idx, 0] + pred[:, 0] / upp).astype(np.int64) + self._tx - hx
        cy = np.rint(self.rest_px[idx, 1] + pred[:, 1] / upp).astype(np.int64) + self._ty - hy
        return _clip(cx, win[:, 0], win[:, 1] - ns.nx + 1), _clip(cy, win[:, 2], win[:, 3] - ns.ny + 1)

    def _wide_search(self, windows):
        """The x travel of the narrowest full window, at the small window's height."""
        nx = int((windows[:, 1] - windows[:, 0] + 1).min())
        if self._wide is None or self._wide.nx != nx:
            self._wide = _near_search(self.template, max(nx, 3), self._near.ny)
        return self._wide

    def _match_windows(self, ns, frame, idx, cx, cy, out) -> np.ndarray:
        """NCC of devices idx over windows whose first template position is (cx, cy); fills out where the peak
        scores at least near_min_score (and the threshold) and lies inside the window. Returns that mask."""
        if len(idx) == 0:
            return np.zeros(0, bool)
        p = self.params
        upp = p.um_per_px
        rx, ry = self.rest_px[:, 0], self.rest_px[:, 1]
        stack = np.empty((len(idx), ns.h, ns.w), np.uint8)
        for j, (x, y) in enumerate(zip(cx.tolist(), cy.tolist())):
            stack[j] = frame[y:y + ns.h, x:x + ns.w]
        # groups of devices small enough to stay in the cache: the cost stays linear in the number of devices
        res = np.concatenate([ns.ncc(stack[g:g + 16]) for g in range(0, len(idx), 16)])
        flat = res.reshape(len(idx), -1)
        best = np.argmax(flat, axis=1)
        by, bx = np.divmod(best, ns.nx)
        score = flat[np.arange(len(idx)), best]
        good = (score >= max(p.score_threshold, self.near_min_score))
        good &= (bx > 0) & (bx < ns.nx - 1) & (by > 0) & (by < ns.ny - 1)
        j = np.flatnonzero(good)
        if len(j):
            r, bx, by, k = res[j], bx[j], by[j], np.arange(len(j))
            dx = _parabolic_many(r[k, by, bx - 1], score[j], r[k, by, bx + 1])
            dy = _parabolic_many(r[k, by - 1, bx], score[j], r[k, by + 1, bx])
            i = idx[j]
            out.x_um[i] = (cx[j] + bx + dx - self._tx - rx[i]) * upp
            out.y_um[i] = (cy[j] + by + dy - self._ty - ry[i]) * upp
            out.score[i] = score[j]
            out.accepted[i] = True
        return good

    def _match_full(self, frame, i, window, out):
        p = self.params
        upp = p.um_per_px
        th, tw = self.template.shape
        rx, ry = self.rest_px[i]
        lx0, lx1, ly0, ly1 = window.tolist()
        if lx1 - lx0 < 2 or ly1 - ly0 < 2:
            out.reasons[i] = "search window outside the frame"
            return
        window = frame[ly0:ly1 + th, lx0:lx1 + tw].astype(np.float32)
        if float(window.std()) < 1e-3:
            out.reasons[i] = "blank search window"
            return
        res = cv2.matchTemplate(window, self.template, cv2.TM_CCOEFF_NORMED)
        res = np.nan_to_num(res, nan=-1.0, posinf=-1.0, neginf=-1.0)
        _, score, _, (bx, by) = cv2.minMaxLoc(res)
        out.score[i] = score
        if score < p.score_threshold:
            out.reasons[i] = f"score {score:.3f} below threshold {p.score_threshold}"
            return
        if bx in (0, res.shape[1] - 1) or by in (0, res.shape[0] - 1):
            out.reasons[i] = "peak on the edge of the search window"
            return
        dx = _parabolic(res[by, bx - 1], res[by, bx], res[by, bx + 1])
        dy = _parabolic(res[by - 1, bx], res[by, bx], res[by + 1, bx])
        out.x_um[i] = (lx0 + bx + dx - self._tx - rx) * upp
        out.y_um[i] = (ly0 + by + dy - self._ty - ry) * upp
        out.accepted[i] = True


@dataclass
class Camera:
    """Renderer + matcher for one camera watching n devices; frame noise from (seed, trial, frame)."""

    params: CameraParams
    n_stages: int = 1
    seed: int = 0
    render_noise: bool = True

    predict: bool = True   # search near the positions of the previous trial's (or this trial's previous) frame
    template: "CutTemplate | None" = None  # match with a template cut from a camera's frame

    def __post_init__(self):
        self.rest_px = array_layout(self.n_stages, self.params)
        self.renderer = Renderer(self.params, self.rest_px)
        if self.template is None:
            self.matcher = Matcher(self.params, self.rest_px)
        else:  # the first device where the cut says; the others at the layout's pitch from it
            rest = self.rest_px - self.rest_px[0] + self.template.rest_px(self.params.um_per_px)
            self.matcher = Matcher(self.params, rest, cut=self.template)
        self.memory = PositionMemory(self.n_stages)
        self._last_faults = (None, None)

    @staticmethod
    def _key(trial, frame_index, attempt):
        # a repeated trial (attempt > 1) sees new noise and new faults
        return (trial, frame_index) if attempt == 1 else (trial, frame_index, attempt)

    def frame(self, exposure_um, trial: int, frame_index: int, attempt: int = 1, rows=None):
        """The frame; rows: only these row spans' background (Renderer.render), the rest 0."""
        rng = stream(self.seed, "camera", *self._key(trial, frame_index, attempt))
        img = self.renderer.render(exposure_um, rng, noise=self.render_noise, rows=rows)[0]
        if self.occluded(trial, frame_index, attempt):
            self._occlude(img, np.atleast_2d(exposure_um), rng)
        return img

    def _faults(self, trial, frame_index, attempt):
        key = (self.seed,) + self._key(trial, frame_index, attempt)
        if self._last_faults[0] != key:   # dropped() and occluded() of one frame draw the same stream
            self._last_faults = (key, stream(self.seed, "camera-faults", *key[1:]).random(2))
        return self._last_faults[1]

    def dropped(self, trial: int, frame_index: int, attempt: int = 1) -> bool:
        # a draw in [0, 1) is never below a rate of 0: no stream made for it (the faults' stream is its own)
        rate = self.params.drop_rate
        return rate > 0 and bool(self._faults(trial, frame_index, attempt)[0] < rate)

    def occluded(self, trial: int, frame_index: int, attempt: int = 1) -> bool:
        rate = self.params.occlusion_rate
        return rate > 0 and bool(self._faults(trial, frame_index, attempt)[1] < rate)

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

    def measure(self, exposure_um, trial: int, frame_index: int, attempt: int = 1, predicted_um=None,
                full_frame: bool = True):
        """Render and match one frame. Returns (frame, MatchResult), or (None, None) for a lost frame.

        predicted_um: (n,) or (n, 2) positions to search near first; by default (predict) the camera's
        memory of the run before this (trial, attempt) at the same frame, else of this run's last frame.
        full_frame False: only the rows the matcher reads get their background (the returned frame is 0
        elsewhere); the match is the same, bit for bit.
        """
        self.memory.begin(trial, attempt)
        if self.dropped(trial, frame_index, attempt):
            return None, None
        rows = None if full_frame else self.matcher.rows_read((self.params.height_px, self.params.width_px))
        img = self.frame(exposure_um, trial, frame_index, attempt, rows=rows)
        if predicted_um is None and self.predict:
            predicted_um = self.memory.prediction(frame_index)
        match = self.matcher.match(img, predicted_um)
        self.memory.store(frame_index, match)
        return img, match


class PositionMemory:
    """Accepted positions (x, y) of the frames of the current run, a (trial, attempt), and of the run before.

    The prediction for frame f: the run before at frame f where it has an accepted position, else the
    latest accepted position of the current run, else none (NaN).
    """

    def __init__(self, n_stages: int):
        self.n = n_stages
        self.run = None
        self.current, self.previous = {}, {}
        self._last = np.full((n_stages, 2), np.nan)

    def begin(self, trial: int, attempt: int):
        run = (int(trial), int(attempt))
        if run != self.run:
            if self.current:
                self.previous = self.current
            self.run, self.current = run, {}
            self._last = np.full((self.n, 2), np.nan)

    def store(self, frame_index: int, match: MatchResult):
        pos = np.where(match.accepted[:, None], np.stack([match.x_um, match.y_um], axis=1), np.nan)
        self.current[int(frame_index)] = pos
        self._last = np.where(match.accepted[:, None], pos, self._last)

    def prediction(self, frame_index: int) -> np.ndarray:
        before = self.previous.get(int(frame_index))
        if before is None:
            return self._last.copy()
        return np.where(np.isfinite(before).all(axis=1)[:, None], before, self._last)


# ---- a real camera's frames: encodings, a template cut from a frame, the image scale

ENCODINGS = {"mono8": (1, np.uint8), "mono16": (1, np.uint16), "rgb8": (3, np.uint8), "bgr8": (3, np.uint8)}
# ITU-R BT.601 luma weights (per mille), as OpenCV's RGB2GRAY uses them
_LUMA_PER_MILLE = {"rgb8": (299, 587, 114), "bgr8": (114, 587, 299)}


def gray_frame(data, height: int, width: int, step: int, encoding: str, bigendian: bool = False) -> np.ndarray:
    """A camera frame (sensor_msgs/Image fields) as the matcher's gray: uint8 (height, width).

    mono8 as it is; mono16 scaled to 0..255 (v * 255 / 65535, rounded); rgb8 and bgr8 by the BT.601
    luma weights (0.299 R + 0.587 G + 0.114 B, rounded). Anything else is a VisionError.
    """
    if encoding not in ENCODINGS:
        raise VisionError(f"image encoding {encoding!r} is not one of {', '.join(ENCODINGS)}")
    channels, dtype = ENCODINGS[encoding]
    row_bytes = width * channels * np.dtype(dtype).itemsize
    raw = np.frombuffer(data, dtype=np.uint8)
    if height < 1 or width < 1 or step < row_bytes or raw.size < step * height:
        raise VisionError(f"{encoding} image data ({raw.size} bytes, step {step}) shorter than "
                          f"{height} rows of {row_bytes} bytes")
    rows = raw[:step * height].reshape(height, step)[:, :row_bytes]
    if encoding == "mono8":
        return rows
    if encoding == "mono16":
        v = np.ascontiguousarray(rows).view(">u2" if bigendian else "<u2").astype(np.uint32)
        return ((v * 255 + 32767) // 65535).astype(np.uint8)
    w = np.asarray(_LUMA_PER_MILLE[encoding], dtype=np.uint32)
    rgb = rows.reshape(height, width, 3).astype(np.uint32)
    return ((rgb @ w + 500) // 1000).astype(np.uint8)


@dataclass(frozen=True)
class CutTemplate:
    """The matcher's template cut from a camera's frame: gray levels (h, w), where its top-left pixel
    sat in that frame (origin_px: column, row) and where the tip was then (x_um from its rest position)."""

    template: np.ndarray
    origin_px: tuple
    x_um: float = 0.0
    source: str = ""

    def rest_px(self, um_per_px: float) -> np.ndarray:
        """The template's top-left pixel (column, row) with the tip at rest."""
        return np.array([self.origin_px[0] - self.x_um / um_per_px, self.origin_px[1]], dtype=float)

    def save(self, path: str):
        with open(path, "wb") as f:  # a file object: np.savez keeps the name as given
            np.savez(f, template=self.template.astype(np.float32), origin_px=np.asarray(self.origin_px, float),
                     x_um=float(self.x_um), source=str(self.source))

    @classmethod
    def load(cls, path: str) -> "CutTemplate":
        try:
            with np.load(path, allow_pickle=False) as z:
                t, origin = z["template"].astype(np.float32), tuple(float(v) for v in z["origin_px"])
                x_um, source = float(z["x_um"]), str(z["source"])
        except (OSError, KeyError, ValueError) as exc:
            raise VisionError(f"template file {path}: not a template written by mems-ilc template ({exc})") from None
        _check_template(t, path)
        return cls(t, origin, x_um, source)


def _check_template(t: np.ndarray, what: str):
    if t.ndim != 2 or min(t.shape) < 5:
        raise VisionError(f"{what}: a template needs at least 5 x 5 pixels, got shape {t.shape}")
    if not np.isfinite(t).all() or float(t.std()) < 1e-3:
        raise VisionError(f"{what}: the template is flat (nothing to match)")


def cut_template(gray: np.ndarray, roi, x_um: float = 0.0, source: str = "") -> CutTemplate:
    """The region roi = (x, y, w, h) px of a gray frame in which the tip is at x_um."""
    x, y, w, h = (int(v) for v in roi)
    if x < 0 or y < 0 or w < 1 or h < 1 or x + w > gray.shape[1] or y + h > gray.shape[0]:
        raise VisionError(f"ROI {x},{y},{w},{h} (x,y,w,h) does not lie inside the "
                          f"{gray.shape[1]}x{gray.shape[0]} frame")
    t = gray[y:y + h, x:x + w].astype(np.float32)
    _check_template(t, f"ROI {x},{y},{w},{h}")
    return CutTemplate(t, (float(x), float(y)), float(x_um), source)


def locate_px(gray: np.ndarray, template: np.ndarray) -> tuple:
    """(column, row) of the template's top-left pixel at its best match over the whole frame (sub-pixel),
    and the score."""
    res = cv2.matchTemplate(gray.astype(np.float32), template.astype(np.float32), cv2.TM_CCOEFF_NORMED)
    res = np.nan_to_num(res, nan=-1.0, posinf=-1.0, neginf=-1.0)
    _, score, _, (bx, by) = cv2.minMaxLoc(res)
    if not (0 < bx < res.shape[1] - 1 and 0 < by < res.shape[0] - 1):
        raise VisionError("the template's best match lies on the frame's edge")
    dx = _parabolic(res[by, bx - 1], res[by, bx], res[by, bx + 1])
    dy = _parabolic(res[by - 1, bx], res[by, bx], res[by + 1, bx])
    return (bx + dx, by + dy), float(score)


def calibrate_um_per_px(frame_a: np.ndarray, frame_b: np.ndarray, template: np.ndarray, distance_um: float,
                        min_score: float = 0.5) -> dict:
    """The image scale from two frames of the target a known distance apart along x (a stage moved
    by a micrometer screw or an interferometer-read step): distance_um / |column shift|."""
    (xa, ya), sa = locate_px(frame_a, template)
    (xb, yb), sb = locate_px(frame_b, template)
    if min(sa, sb) < min_score:
        raise VisionError(f"the template matches the frames with scores {sa:.3f} and {sb:.3f} (below {min_score})")
    shift = xb - xa
    if abs(shift) < 2.0:
        raise VisionError(f"the target moved {shift:.2f} px between the frames: too little to scale from")
    return {"um_per_px": abs(float(distance_um)) / abs(shift), "shift_px": float(shift),
            "lateral_px": float(yb - ya), "scores": (sa, sb)}


# ---- pairing a camera's frames (stamped by its own clock) with the trigger instants

PAIRINGS = ("stamp", "sequence")
# what TriggerPairing counts: pairs made, frames paired with no trigger, frames that would pair with a
# trigger already paired (or with two), triggers that no frame came for
PAIR_COUNTS = ("paired", "frames_unpaired", "frames_doubled", "triggers_without_frame")


@dataclass
class Pair:
    meta: dict      # the trigger's (run, trial, attempt, frame)
    t_ns: int       # the trigger instant (the measurement's stamp)
    frame: object   # what came with the frame (its image)


class TriggerPairing:
    """Frames paired with camera triggers, by stamp or by sequence.

    stamp:    a frame stamped t (the camera's clock) pairs with the trigger at s when
              |t - (s + offset_ns)| <= tolerance_ns. A frame may come before its trigger: it waits
              until a later trigger shows that its own will not come.
    sequence: the n-th frame of a train pairs with the n-th trigger of the train. Trains of triggers
              are the (run, trial, attempt) of their meta; a camera's frames are numbered by their
              stamps, n = round((t - t_first) / period_ns), and a frame whose n would be past
              frames_per_train starts the next train. The i-th frame train pairs with the i-th trigger train.
    counts: PAIR_COUNTS, cumulative.
    """

    def __init__(self, mode: str, period_ns: int, frames_per_train: int, tolerance_ns: int = 0,
                 offset_ns: int = 0, keep: int = 1000):
        if mode not in PAIRINGS:
            raise VisionError(f"pairing must be one of {', '.join(PAIRINGS)}, got {mode!r}")
        self.mode, self.period_ns, self.per_train = mode, int(period_ns), int(frames_per_train)
        self.tol, self.offset, self.keep = int(tolerance_ns), int(offset_ns), int(keep)
        self.counts = {k: 0 for k in PAIR_COUNTS}
        self._triggers = []          # stamp: [expected camera stamp, meta, t_ns, used], in arrival order
        self._pending = []           # frames waiting: stamp (t, frame); sequence (train, n, frame)
        self._last_frame_t = None    # stamp: the newest frame's stamp
        self._ftrain, self._ft0 = -1, None
        self._ttrains, self._tkeys = {}, {}   # sequence: train index -> [[meta, t_ns, used]], key -> index

    def trigger(self, meta: dict, t_ns: int) -> list:
        if self.mode == "stamp":
            self._triggers.append([int(t_ns) + self.offset, meta, int(t_ns), False])
            return self._stamp_pending()
        key = (meta.get("run"), meta.get("trial"), meta.get("attempt", "1"))
        if key not in self._tkeys:
            self._tkeys[key] = len(self._tkeys)
            self._ttrains[self._tkeys[key]] = []
            self._close_trains()
            while len(self._ttrains) > 64:  # a camera that sends nothing: the oldest trains go, counted
                self.counts["triggers_without_frame"] += sum(not tr[-1] for tr in self._ttrains.pop(min(self._ttrains)))
        self._ttrains[self._tkeys[key]].append([meta, int(t_ns), False])
        return self._sequence_pending()

    def frame(self, t_ns: int, frame) -> list:
        if self.mode == "stamp":
            self._pending.append((int(t_ns), frame))
            self._last_frame_t = int(t_ns) if self._last_frame_t is None else max(self._last_frame_t, int(t_ns))
            return self._stamp_pending()
        n = None if self._ft0 is None else int(round((int(t_ns) - self._ft0) / self.period_ns))
        if n is None or not 0 <= n < self.per_train:
            self._ftrain, self._ft0, n = self._ftrain + 1, int(t_ns), 0
            self._close_trains()
        self._pending.append((self._ftrain, n, frame))
        return self._sequence_pending()

    def _use(self, trig, meta, t_ns, frame, out):
        """Pair frame with trig (a list whose last item is its used flag) unless it is paired already."""
        if trig[-1]:
            self.counts["frames_doubled"] += 1
            return
        trig[-1] = True
        self.counts["paired"] += 1
        out.append(Pair(meta, t_ns, frame))

    def _stamp_pending(self) -> list:
        out, waiting = [], []
        latest = self._triggers[-1][0] if self._triggers else None
        for t, frame in self._pending:
            near = [tr for tr in self._triggers if abs(t - tr[0]) <= self.tol]
            if len(near) > 1:
                self.counts["frames_doubled"] += 1
            elif near:
                self._use(near[0], near[0][1], near[0][2], frame, out)
            elif latest is not None and latest > t + self.tol:  # triggers come in order: its own is not coming
                self.counts["frames_unpaired"] += 1
            else:
                waiting.append((t, frame))
        self._pending = waiting[-self.keep:]
        self.counts["frames_unpaired"] += len(waiting) - len(self._pending)
        self._expire_triggers()
        return out

    def _expire_triggers(self):
        """Triggers that no frame can pair with any more (a newer frame is past them), and the oldest
        beyond keep; those never paired are counted."""
        seen = self._last_frame_t
        keep = []
        for tr in self._triggers:
            if seen is not None and tr[0] < seen - self.tol:
                self.counts["triggers_without_frame"] += not tr[-1]
            else:
                keep.append(tr)
        drop, self._triggers = keep[:-self.keep], keep[-self.keep:]
        self.counts["triggers_without_frame"] += sum(not tr[-1] for tr in drop)

    def _sequence_pending(self) -> list:
        out, waiting = [], []
        for train, n, frame in self._pending:
            trigs = self._ttrains.get(train)
            if trigs is not None and n < len(trigs):
                self._use(trigs[n], trigs[n][0], trigs[n][1], frame, out)
            elif train + 1 in self._ttrains or (trigs is None and train < min(self._ttrains, default=train + 1)):
                self.counts["frames_unpaired"] += 1    # its train's triggers are complete (or long gone)
            else:
                waiting.append((train, n, frame))
        self._pending = waiting[-self.keep:]
        self.counts["frames_unpaired"] += len(waiting) - len(self._pending)
        return out

    def _close_trains(self):
        """Trigger trains that both streams have moved past: their triggers without a frame are counted."""
        for i in sorted(self._ttrains):
            if i < self._ftrain and i + 1 in self._ttrains and not any(p[0] <= i for p in self._pending):
                self.counts["triggers_without_frame"] += sum(not tr[-1] for tr in self._ttrains.pop(i))
