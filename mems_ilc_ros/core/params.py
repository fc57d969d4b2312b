"""One parameter schema for the core runner and the ROS nodes.

An experiment is a ROS 2 parameter file: a `/**` block with the keys every node shares and one
`ros__parameters` block per node. The nodes declare exactly these parameters (with descriptors
and on-set checks built from the same entries); the core runner reads the same file through
`load_experiment`. Unknown keys are errors that name the key.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import yaml

NODES = ("stage_node", "camera_node", "estimator_node", "ilc_node", "trial_recorder")
GRAPH_NODES = NODES[:4]  # the four nodes every run needs; the recorder is optional


class ParamError(ValueError):
    """A parameter value or file that cannot be used."""


@dataclass(frozen=True)
class Param:
    name: str
    default: Any
    description: str
    min: float | None = None
    max: float | None = None
    choices: tuple = ()
    positive: bool = False      # strictly > 0 (min is inclusive)
    read_only: bool = False

    @property
    def kind(self):
        return type(self.default)

    def check(self, value) -> str | None:
        """None when value is acceptable, else the reason."""
        t = self.kind
        if t is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if t is int and isinstance(value, bool) or not isinstance(value, t):
            return f"{self.name} must be {t.__name__}, got {type(value).__name__} {value!r}"
        if t in (int, float):
            if value != value or value in (float("inf"), float("-inf")):
                return f"{self.name} must be finite"
            if self.positive and not value > 0:
                return f"{self.name} must be > 0, got {value}"
            if self.min is not None and value < self.min:
                return f"{self.name} must be >= {self.min}, got {value}"
            if self.max is not None and value > self.max:
                return f"{self.name} must be <= {self.max}, got {value}"
        if self.choices and value not in self.choices:
            return f"{self.name} must be one of {', '.join(map(str, self.choices))}; got {value!r}"
        return None

    def coerce(self, value):
        if self.kind is float and isinstance(value, int) and not isinstance(value, bool):
            return float(value)
        return value


def _p(*args, **kw):
    return Param(*args, **kw)


SHARED = [
    _p("experiment", "", "experiment name, used in summaries and bags"),
    _p("seed", 0, "seed of every random stream (stage wear, contact, camera noise)", min=0),
    _p("n_stages", 1, "number of stages driven and watched", min=1, max=256),
    _p("first_stage_index", 0, "array index of the first stage of this run: stage i draws its gain, shape and "
       "wear errors, contact scatter and reference phase from index first_stage_index + i, so a one-stage run "
       "with first_stage_index i is stage i of an array run", min=0, max=100000),
    _p("control_rate_hz", 1000.0, "control and estimation rate f_i", positive=True, max=100000.0),
    _p("camera_rate_hz", 10.0, "camera frame rate f_c; f_i must be a multiple", positive=True),
    _p("ground_truth_rate_hz", 100.0, "rate of the ground-truth samples used for scoring", positive=True),
    _p("duration_s", 2.0, "length of one trial", positive=True, max=3600.0),
    _p("v_max_v", 10.0, "upper voltage limit of the actuators (the lower limit is 0 V)", positive=True, max=60.0),
    _p("auth_key_file", "", "the run's key (core/auth.py): every message is tagged with it and every tag checked; "
       "a file of the user's, mode 0600 (`mems-ilc key PATH` makes one). Empty: no tags", read_only=True),
    _p("allow_unauthenticated", False, "stage_node: run without a key, so that any process on the ROS domain can "
       "get a feedforward played (for a bench with no other user only)", read_only=True),
]

STAGE = [
    _p("true_gain", 0.978, "hidden gain factor c of the simulated device", positive=True),
    _p("true_shape_slope_per_v", 0.015, "shape error s: static map c h(u) (1 + s (u - pivot))", min=-0.2, max=0.2),
    _p("true_shape_pivot_v", 4.5, "pivot voltage of the shape error", min=0.0),
    _p("true_pole_rad_s", 85.0, "true pole of the simulated device", positive=True),
    _p("wear_per_trial", 0.0, "relative gain lost per trial (wear)", min=0.0, max=0.1),
    _p("contact_spread", 0.0, "relative std of the per-trial contact-resistance gain", min=0.0, max=0.2),
    _p("stage_gain_spread", 0.0, "relative std of the per-stage gain (arrays)", min=0.0, max=0.5),
    _p("stage_shape_spread_per_v", 0.0, "std of the per-stage shape slope (arrays)", min=0.0, max=0.1),
    _p("stage_wear_spread", 0.0, "relative std of the per-stage wear rate (arrays)", min=0.0, max=1.0),
    _p("exposure_s", 1e-3, "camera exposure, starting at the trigger instant", min=0.0, max=0.1),
    _p("exposure_samples", 5, "sub-instants of the exposure sent for motion blur", min=1, max=100),
    _p("trigger_jitter_s", 0.0, "std of the delay between trigger stamp and exposure start", min=0.0, max=0.01),
    _p("interlock_policy", "clip", "samples outside [0, v_max_v]: clip (and report) or reject the trial",
       choices=("clip", "reject")),
    _p("real_time_factor", 0.0, "sim seconds per wall second; 0 runs as fast as the graph allows", min=0.0),
    _p("tick_s", 0.1, "sim time advanced per tick (one /clock message and one chunk per topic)", positive=True),
]

CAMERA = [
    _p("um_per_px", 0.35, "image scale", positive=True),
    _p("width_px", 1280, "frame width (full area of interest)", min=64, max=8192),
    _p("height_px", 1024, "frame height", min=64, max=8192),
    _p("blur_sigma_px", 1.2, "optical blur (Gaussian PSF sigma)", min=0.3, max=20.0),
    _p("background_dn", 40.0, "background grey level", min=0.0, max=255.0),
    _p("pattern_dn", 150.0, "brightness of the device above the background", min=1.0, max=255.0),
    _p("shot_noise_gain", 0.25, "shot-noise variance per DN of signal", min=0.0),
    _p("read_noise_dn", 2.0, "read noise std", min=0.0),
    _p("jitter_um", 0.22, "scene vibration: std of a common frame offset", min=0.0),
    _p("score_threshold", 0.5, "frames matching below this NCC score are rejected", min=0.01, max=0.99),
    _p("travel_min_um", -5.0, "matcher search range along x, from the rest position"),
    _p("travel_max_um", 75.0, "matcher search range along x, from the rest position"),
    _p("search_margin_um", 4.0, "extra search margin along x and lateral window", positive=True),
    _p("drop_rate", 0.0, "fault injection: fraction of frames lost", min=0.0, max=1.0),
    _p("occlusion_rate", 0.0, "fault injection: fraction of frames with the tips hidden", min=0.0, max=1.0),
    _p("render", True, "render synthetic frames from the stage's exposure positions"),
    _p("publish_images", True, "publish rendered frames on camera/image_raw"),
    _p("image_topic", "camera/image_raw", "frames to match when render is false"),
]

ESTIMATOR = [
    _p("pole_rad_s", 85.0, "model pole (eq. 1)", positive=True),
    _p("q_um2", 1e-4, "model noise variance per control step (eq. 11)", positive=True),
    _p("r_um2", 0.0625, "measurement noise variance (eq. 12)", positive=True),
    _p("x0_um", 0.0, "initial estimate (eq. 8)"),
    _p("p0_um2", 1e-6, "initial variance (eq. 9)", min=0.0),
    _p("beta_correction", False, "adaptive gain correction, eq. 20-21"),
    _p("beta_update", "paper", "paper: eq. 21 as printed; newton: exact step on the affine residual",
       choices=("paper", "newton")),
    _p("beta_model", "scalar", "scalar: one factor beta (eq. 21); affine: beta(u) = beta + slope (u - pivot), "
       "fitted to the residuals over trials", choices=("scalar", "affine")),
    _p("beta_pivot_v", 4.5, "affine beta(u): the voltage where beta applies", min=0.0),
    _p("beta_forgetting", 0.8, "affine beta(u): weight per trial of the earlier trials' residuals", min=0.0, max=1.0),
    _p("beta_alpha", 0.2, "learning gain alpha of eq. 21", positive=True, max=2.0),
    _p("beta_tol_um", 0.005, "stop when |mean residual| < tol", positive=True),
    _p("beta_max_passes", 50, "maximum search passes per trial", min=1, max=10000),
    _p("beta_min", 0.5, "lower bound of beta", positive=True, max=1.0),
    _p("beta_max", 2.0, "upper bound of beta", min=1.0),
    _p("g_min_um_per_v", 0.5, "guard of eq. 21: skip when |g(u_avg)| is smaller", positive=True),
    _p("use_first_frame", False, "use the frame at k = 0 (off: x(0) is the rest state of eq. 8-9)"),
    _p("trial_timeout_s", 5.0, "wall time to wait for a trial's missing frames before estimating", positive=True),
]

ILC = [
    _p("gamma", 0.07, "learning gain of eq. 5", positive=True),
    _p("trials", 15, "number of trials", min=1, max=100000),
    _p("mode", "estimator", "measurement: learn from 10 Hz frames (A, B); estimator: from the estimate (C, D)",
       choices=("measurement", "estimator")),
    _p("first_input", "zero", "trial 1 input: zero (the paper) or inverse (h^-1 of the reference)",
       choices=("zero", "inverse")),
    _p("bound_policy", "error", "when 0 < gamma h'(u) < 2 fails over the reference: error or warn",
       choices=("error", "warn")),
    _p("ilc_law", "p_type", "estimator mode: p_type (eq. 5), q_filtered (zero-phase low-pass Q on eq. 5) or "
       "norm_optimal (lifted, from the estimator's model)", choices=("p_type", "q_filtered", "norm_optimal")),
    _p("q_cutoff_hz", 50.0, "q_filtered: cut-off of Q", positive=True),
    _p("norm_lambda", 0.01, "norm_optimal: weight of the input change (larger: slower, less noise)", positive=True),
    _p("norm_input_weights", "column", "norm_optimal: penalty of each input sample: column (by how much of the "
       "trial it reaches, so the trial's end converges as fast as the rest) or uniform",
       choices=("column", "uniform")),
    _p("reference_kind", "offset_sine", "half_sine, offset_sine or csv", choices=("half_sine", "offset_sine", "csv")),
    _p("reference_amplitude_um", 9.5, "reference amplitude", min=0.0),
    _p("reference_offset_um", 25.0, "reference offset (offset_sine)"),
    _p("reference_frequency_hz", 4.0, "reference frequency (offset_sine)", min=0.0),
    _p("reference_phase_step_rad", 0.0, "phase shift between consecutive stages (arrays)"),
    _p("reference_csv", "", "CSV file with columns t_s, r_um (reference_kind csv)"),
    _p("min_good_frames", 0.5, "a trial with a smaller fraction of accepted frames is repeated, not learned from",
       min=0.0, max=1.0),
    _p("max_repeats", 3, "repeats of one trial before the experiment stops with an error", min=0, max=100),
    _p("divergence_trials", 3, "stop learning after this many trials in a row with a growing measured error "
       "(0: never)", min=0, max=1000),
    _p("divergence_factor", 2.0, "... and grew by this factor over those trials (noise alone does not stop "
       "learning)", min=1.0, max=100.0),
    _p("wait_timeout_s", 10.0, "wall time to wait for a trial's data before declaring what is missing",
       positive=True),
    _p("state_file", "", "where ilc_node keeps its state after every trial (atomically); on start-up an existing "
       "file resumes the experiment. Empty: no state kept"),
]

RECORDER = [
    _p("record", True, "record the run into a rosbag2 (MCAP) bag; false leaves the recorder out of the graph"),
    _p("bag_path", "", "bag directory to create (must not exist); empty: mems_ilc_<experiment>_<date>_<time>"),
    _p("record_images", False, "also record camera/image_raw (about 1.3 MB per frame)"),
]

SCHEMA = {"shared": SHARED, "stage_node": STAGE, "camera_node": CAMERA,
          "estimator_node": ESTIMATOR, "ilc_node": ILC, "trial_recorder": RECORDER}


def node_schema(node: str) -> list[Param]:
    """Every parameter a node declares: the shared ones and its own."""
    return SHARED + SCHEMA[node]


def defaults(node: str) -> dict:
    return {p.name: p.default for p in node_schema(node)}


def check_values(node: str, values: dict) -> dict:
    """Checked and coerced copy of values for node; ParamError names the first bad key."""
    table = {p.name: p for p in node_schema(node)}
    out = {}
    for key, value in values.items():
        if key == "use_sim_time":
            continue
        if key not in table:
            raise ParamError(f"unknown parameter {key!r} for {node}")
        reason = table[key].check(value)
        if reason:
            raise ParamError(f"{node}: {reason}")
        out[key] = table[key].coerce(value)
    return out


def check_consistency(shared: dict):
    """Cross-parameter rules the rates must obey."""
    f_i, f_c, f_g = shared["control_rate_hz"], shared["camera_rate_hz"], shared["ground_truth_rate_hz"]
    for name, ratio in (("control_rate_hz / camera_rate_hz", f_i / f_c),
                        ("control_rate_hz / ground_truth_rate_hz", f_i / f_g),
                        ("duration_s * camera_rate_hz", shared["duration_s"] * f_c)):
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ParamError(f"{name} = {ratio:g} must be a whole number >= 1")


def _node_key(key: str) -> str:
    return key.strip("/").split("/")[-1] if key != "/**" else "/**"


def load_experiment(path: str, overrides: dict | None = None) -> dict:
    """Read a ROS 2 parameter file: {node: {param: value}} with shared keys merged and checked."""
    try:
        with open(path) as fh:
            doc = yaml.safe_load(fh)
    except (OSError, yaml.YAMLError) as exc:
        raise ParamError(f"cannot read parameter file {path}: {exc}") from exc
    if not isinstance(doc, dict):
        raise ParamError(f"{path}: not a ROS 2 parameter file (expected a mapping of node names)")
    blocks = {}
    for key, block in doc.items():
        name = _node_key(str(key))
        if name != "/**" and name not in NODES:
            raise ParamError(f"{path}: unknown node {key!r} (known: /**, {', '.join(NODES)})")
        if not isinstance(block, dict) or set(block) != {"ros__parameters"}:
            raise ParamError(f"{path}: block {key!r} must hold exactly one 'ros__parameters' mapping")
        blocks[name] = dict(block["ros__parameters"] or {})
    shared_names = {p.name for p in SHARED}
    shared_raw = blocks.get("/**", {})
    for key in shared_raw:
        if key not in shared_names and key != "use_sim_time":
            raise ParamError(f"{path}: unknown shared parameter {key!r} in /** (shared: {', '.join(sorted(shared_names))})")
    out = {}
    for node in NODES:
        values = defaults(node)
        merged = {**shared_raw, **blocks.get(node, {})}
        values.update(check_values(node, merged))
        if overrides:
            values.update(check_values(node, {k: v for k, v in overrides.items() if k in values}))
        out[node] = values
    check_consistency(out["ilc_node"])
    return out
