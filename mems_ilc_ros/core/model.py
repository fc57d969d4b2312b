"""The stage model of eq. 1-4 as parameters: the gain polynomial g(u), the pole, and the voltage
range over which the model was identified and holds.

    (1/p) x' + x = beta g(u) u      (eq. 1),   g(u) = sum_i c_i u^(n-i)  (eq. 2, highest power first)

The paper's eq. 1-2 are PAPER, the default of every function that takes a model. A model is read
from an experiment's shared keys (model_gain_poly_um_per_v, model_pole_rad_s, model_v_valid_v) or
from a model file those keys are in (model_file: a ROS 2 parameter file with a `/**` block, so the
same file can be given to the nodes as a parameter file of its own). `mems-ilc identify` writes one.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import yaml

# eq. 2: g(u) = -0.000144u^6 + 0.00532u^5 - 0.0634u^4 + 0.268u^3 + 0.00588u^2 - 0.125u + 0.0237 (um/V)
PAPER_GAIN_POLY = (-0.000144, 0.00532, -0.0634, 0.268, 0.00588, -0.125, 0.0237)
PAPER_POLE_RAD_S = 85.0          # eq. 1: (1/85) x' + x = beta g(u) u
PAPER_V_VALID_V = (0.0, 10.0)    # the paper's tests drove the actuators up to 10 V
BRANCH_STEP_V = 0.01             # the increasing branch starts at h's last minimum, rounded up to this

KEYS = ("model_gain_poly_um_per_v", "model_pole_rad_s", "model_v_valid_v")


class ModelError(ValueError):
    """A model that cannot be used (bad coefficients, pole or range, or an unreadable model file)."""


@dataclass(frozen=True)
class Model:
    """g(u) (um/V, highest power first), the pole p (rad/s) and the valid range [lo, hi] (V).

    branch_start_v: where the increasing branch of h(u) = g(u) u starts (h is inverted and the
    convergence bound checked on it); None: h's last local minimum below the valid range's end,
    rounded up to BRANCH_STEP_V (0.45 V for the paper's fit, whose minimum is at 0.4499 V), or the
    range's start when h has no minimum there.
    """

    gain_poly: tuple
    pole_rad_s: float
    v_valid: tuple = PAPER_V_VALID_V
    branch_start_v: float | None = None
    _poly: np.ndarray = field(init=False, repr=False, compare=False)
    _deriv: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        try:
            poly = tuple(float(c) for c in self.gain_poly)
            lo, hi = (float(v) for v in self.v_valid)
            pole = float(self.pole_rad_s)
        except (TypeError, ValueError) as exc:
            raise ModelError(f"model: gain polynomial, pole and valid range must be numbers ({exc})") from None
        if not poly or not all(math.isfinite(c) for c in poly):
            raise ModelError(f"model: the gain polynomial needs at least one finite coefficient, got {list(poly)}")
        if not (math.isfinite(pole) and pole > 0):
            raise ModelError(f"model: the pole must be > 0 rad/s, got {pole}")
        if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 <= lo < hi):
            raise ModelError(f"model: the valid range must be 0 <= lo < hi V, got [{lo}, {hi}]")
        object.__setattr__(self, "gain_poly", poly)
        object.__setattr__(self, "pole_rad_s", pole)
        object.__setattr__(self, "v_valid", (lo, hi))
        object.__setattr__(self, "_poly", np.array(poly))
        object.__setattr__(self, "_deriv", np.polyder(np.array(poly)))
        if self.branch_start_v is None:
            object.__setattr__(self, "branch_start_v", self._branch_start())
        if not self.branch_start_v < hi or not self.static_slope(0.5 * (self.branch_start_v + hi)) > 0:
            raise ModelError(f"model: h(u) = g(u) u does not increase inside the valid range [{lo}, {hi}] V")

    # ------------------------------------------------------------ g, h, h'
    def gain(self, u):
        """g(u), um/V."""
        return np.polyval(self._poly, u)

    def gain_at(self, u: float) -> float:
        """g(u) at one voltage, um/V: np.polyval's steps (y = y u + c from y = 0) on Python floats."""
        y = 0.0
        for c in self.gain_poly:
            y = y * u + c
        return y

    def static_map(self, u):
        """h(u) = g(u) u, the static displacement (eq. 4 with beta = 1), um."""
        u = np.asarray(u, dtype=float)
        out = np.full(u.shape, self._poly[0])
        for c in self._poly[1:]:  # Horner, in place
            out *= u
            out += c
        out *= u
        return out

    def static_slope(self, u):
        """h'(u) = g'(u) u + g(u), um/V."""
        u = np.asarray(u, dtype=float)
        return np.polyval(self._deriv, u) * u + np.polyval(self._poly, u)

    def _h_poly(self) -> np.ndarray:
        return np.append(self._poly, 0.0)  # h(u) = g(u) u as one polynomial

    def _critical_points(self) -> np.ndarray:
        d = np.polyder(self._h_poly())
        if not np.any(d):
            return np.array([])
        roots = np.roots(d)
        return np.sort(roots[np.abs(roots.imag) < 1e-9].real)

    def _branch_start(self) -> float:
        lo, hi = self.v_valid
        d2 = np.polyder(self._h_poly(), 2)
        minima = [r for r in self._critical_points() if lo <= r < hi and np.polyval(d2, r) > 0]
        if not minima:
            return lo
        start = math.ceil(max(minima) / BRANCH_STEP_V - 1e-9) * BRANCH_STEP_V
        return float(round(start, 9))

    def monotonic_limit_v(self) -> float:
        """Upper end of the increasing branch of h(u): the first root of h'(u) above branch_start_v, V
        (inf when h never turns back). Past it the static map folds back (h' < 0), so its inverse and the
        convergence bound 0 < gamma h'(u) < 2 are meaningless there: no voltage limit may exceed it."""
        real = self._critical_points()
        real = real[real > self.branch_start_v + 1e-6]
        return float(real.min()) if real.size else math.inf

    def inverse_table(self, v_max):
        """(h(u), u) on 4001 points of the increasing branch [branch_start_v, v_max]: h^-1 by interpolation."""
        grid = np.linspace(self.branch_start_v, v_max, 4001)
        return self.static_map(grid), grid

    def inverse_static_map(self, x_um, v_max):
        """u with h(u) = x on the increasing branch [branch_start_v, v_max]; clipped to that branch."""
        return np.interp(np.asarray(x_um, dtype=float), *self.inverse_table(v_max))

    def discretize(self, dt, beta=1.0):
        """Exact zero-order-hold discretization of eq. 1 (eq. 3): A_d = e^{-p dt}, B_d = (1 - A_d) beta."""
        if not (np.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be positive and finite, got {dt!r}")
        a_d = float(np.exp(-self.pole_rad_s * dt))
        return a_d, (1.0 - a_d) * beta

    # ------------------------------------------------------------ as parameters
    def as_params(self) -> dict:
        return {"model_gain_poly_um_per_v": [float(c) for c in self.gain_poly],
                "model_pole_rad_s": float(self.pole_rad_s),
                "model_v_valid_v": [float(v) for v in self.v_valid]}

    def write(self, path: str, comment: str = ""):
        """The model as a ROS 2 parameter file (a `/**` block of the shared model keys)."""
        head = "".join(f"# {line}\n" for line in comment.splitlines())
        with open(path, "w") as fh:
            fh.write(head)
            yaml.safe_dump({"/**": {"ros__parameters": self.as_params()}}, fh, sort_keys=False,
                           default_flow_style=None)


PAPER = Model(PAPER_GAIN_POLY, PAPER_POLE_RAD_S, PAPER_V_VALID_V, branch_start_v=0.45)


def from_values(values: dict) -> Model:
    """A model from the three model keys of a parameter dict."""
    try:
        poly, valid = tuple(values["model_gain_poly_um_per_v"]), tuple(values["model_v_valid_v"])
    except TypeError:
        raise ModelError("model: model_gain_poly_um_per_v and model_v_valid_v must be lists of numbers") from None
    if len(valid) != 2:
        raise ModelError(f"model: model_v_valid_v must be [lo, hi] V, got {list(valid)}")
    return Model(poly, values["model_pole_rad_s"], valid)


def read_file(path: str) -> dict:
    """The model keys of a model file (a ROS 2 parameter file whose `/**` block holds them)."""
    try:
        with open(path) as fh:
            doc = yaml.safe_load(fh)
    except (OSError, yaml.YAMLError) as exc:
        raise ModelError(f"cannot read model file {path}: {exc}") from None
    block = doc.get("/**") if isinstance(doc, dict) else None
    values = block.get("ros__parameters") if isinstance(block, dict) else None
    if not isinstance(values, dict) or set(doc) != {"/**"} or set(block) != {"ros__parameters"}:
        raise ModelError(f"model file {path}: expected one '/**' block with 'ros__parameters'")
    unknown = sorted(set(values) - set(KEYS))
    missing = [k for k in KEYS if k not in values]
    if unknown or missing:
        raise ModelError(f"model file {path}: " + (f"unknown keys {unknown}" if unknown else f"missing {missing}"))
    return values


def from_params(p: dict) -> Model:
    """The experiment's model: its model file when model_file is set, else its model keys.

    With a model file, the model keys must be left at their defaults (one source for the model).
    """
    path = p.get("model_file", "")
    if not path:
        return from_values(p) if all(k in p for k in KEYS) else PAPER
    default = PAPER.as_params()
    set_here = [k for k in KEYS if k in p and list(np.atleast_1d(p[k])) != list(np.atleast_1d(default[k]))]
    if set_here:
        raise ModelError(f"model_file {path} is set, and so is {set_here[0]}: give the model in one place")
    values = read_file(path)
    try:
        return from_values(values)
    except ModelError as exc:
        raise ModelError(f"model file {path}: {exc}") from None
