"""One parameter schema for the core runner and the ROS nodes.

An experiment is a ROS 2 parameter file: a `/**` block with the keys every node shares and one
`ros__parameters` block per node (`/**/stage_node:` keys, so the file works in any namespace).
The nodes declare exactly these parameters (with descriptors and on-set checks built from the
same entries); the core runner reads the same file through `load_experiment`, and the core's
parameter dataclasses are built from it (`from_schema`). Unknown keys are errors that name the key.

A parameter set at run time either takes effect (LIVE) or is refused with the reason: every
other parameter is read-only while the node runs.
"""
from __future__ import annotations

import dataclasses
import os
import re
from dataclasses import dataclass
from typing import Any

import yaml

from . import model as model_mod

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
    max_reason: str = ""        # why max is the limit, appended to the refusal
    pattern: str = ""           # a str value must match this regex (fully), or be empty
    pattern_text: str = ""      # ... said in words

    @property
    def kind(self):
        return type(self.default)

    def check(self, value) -> str | None:
        """None when value is acceptable, else the reason."""
        t = self.kind
        if t is list:
            return _list_reason(self.name, value)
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
                why = f": {self.max_reason}" if self.max_reason else ""
                return f"{self.name} must be <= {self.max:g}, got {value}{why}"
        if self.pattern and value and not re.fullmatch(self.pattern, value):
            return f"{self.name} {self.pattern_text}, got {value!r}"
        if self.choices and value not in self.choices:
            return f"{self.name} must be one of {', '.join(map(str, self.choices))}; got {value!r}"
        return None

    def coerce(self, value):
        if self.kind is list:  # rclpy hands a double array over as array.array
            return [float(v) for v in value]
        if self.kind is float and isinstance(value, int) and not isinstance(value, bool):
            return float(value)
        return value


def _list_reason(name, value) -> str | None:
    """A list of floats (a ROS double array), or the reason it is not one."""
    if isinstance(value, (str, bytes, dict)) or not hasattr(value, "__iter__"):
        return f"{name} must be a list of numbers, got {type(value).__name__} {value!r}"
    items = list(value)
    if not items:
        return f"{name} must hold at least one number"
    for v in items:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            return f"{name} must be a list of numbers, got {v!r} in it"
        if v != v or v in (float("inf"), float("-inf")):
            return f"{name} must hold finite numbers, got {v!r}"
    return None


def _p(*args, **kw):
    return Param(*args, **kw)


NAME_PATTERN = r"[A-Za-z][A-Za-z0-9_]*"  # what bag paths and ROS topic names accept
V_MAX_LIMIT_V = model_mod.PAPER.monotonic_limit_v()  # about 16.54 V: the paper's h'(u) > 0 up to it
V_MAX_REASON = ("beyond it the model's static map h(u) = g(u) u (eq. 2) is no longer increasing (h'(u) < 0), "
                "so its inverse and the convergence bound 0 < gamma h'(u) < 2 do not hold")

SHARED = [
    _p("experiment", "", "experiment name, used in summaries, bags and topics", pattern=NAME_PATTERN,
       pattern_text="must start with a letter and hold only letters, digits and _ (it names bags and topics)"),
    _p("seed", 0, "seed of every random stream (stage wear, contact, camera noise)", min=0),
    _p("n_stages", 1, "number of stages driven and watched", min=1, max=256),
    _p("first_stage_index", 0, "array index of the first stage of this run: stage i draws its gain, shape and "
       "wear errors, contact scatter and reference phase from index first_stage_index + i, so a one-stage run "
       "with first_stage_index i is stage i of an array run", min=0, max=100000),
    _p("control_rate_hz", 1000.0, "control and estimation rate f_i", positive=True, max=100000.0),
    _p("camera_rate_hz", 10.0, "camera frame rate f_c; f_i must be a multiple", positive=True),
    _p("ground_truth_rate_hz", 100.0, "rate of the ground-truth samples used for scoring", positive=True),
    _p("duration_s", 2.0, "length of one trial", positive=True, max=3600.0),
    _p("v_max_v", 10.0, "upper voltage limit of the actuators (the lower limit is 0 V); fixed when a node starts, "
       "at most the end of the monotonic range of the model's h(u) (16.54 V for the paper's)", positive=True),
    _p("model_file", "", "the stage model (eq. 1-2) from this file: a ROS 2 parameter file of the three model_* "
       "keys in a /** block, as `mems-ilc identify` writes it; empty: the model_* keys below"),
    _p("model_gain_poly_um_per_v", list(model_mod.PAPER_GAIN_POLY), "the model's gain polynomial g(u) (eq. 2), "
       "any order, highest power first, um/V; default: the paper's"),
    _p("model_pole_rad_s", model_mod.PAPER_POLE_RAD_S, "the model's pole (eq. 1)", positive=True),
    _p("model_v_valid_v", list(model_mod.PAPER_V_VALID_V), "[lo, hi]: the voltages over which the model was "
       "identified and holds"),
    _p("auth_key_file", "", "the run's key (core/auth.py): every message is tagged with it and every tag checked; "
       "a file of the user's, mode 0600 (`mems-ilc key PATH` makes one). Empty: no tags"),
    _p("publish_plot_streams", False, "also publish plot/reference, plot/ground_truth, plot/estimate and "
       "plot/measurement: one stamped sensor_msgs/JointState per sample (sim time, m) for Foxglove and "
       "PlotJuggler (off: they cost about one message per control sample); the recorder then records them"),
    _p("allow_unauthenticated", False, "stage_node: run without a key, so that any process on the ROS domain can "
       "get a feedforward played (for a bench with no other user only)"),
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
    _p("tick_s", 0.1, "sim time advanced per tick (one /clock message and one chunk per topic)", positive=True,
       max=3600.0),
    _p("fast_tick_s", 1.0, "sim time advanced per tick while real_time_factor is 0 (as fast as the graph allows): "
       "fewer, larger chunks of the same samples; at least tick_s, at most half a trial, and tick_s while "
       "an image topic has readers (core/rates.tick_steps); 0: tick_s", min=0.0, max=3600.0),
    _p("driver", "sim", "the device behind the stage: a driver of the entry-point group mems_ilc_ros.stage_drivers "
       "(stage_driver.py); sim: the simulated stage", pattern=r"[A-Za-z][A-Za-z0-9_.-]*",
       pattern_text="must start with a letter and hold only letters, digits and _ . - (an entry-point name)"),
    _p("lifecycle_autostart", True, "the managed stage configures and activates itself when it starts; false: it "
       "waits in unconfigured for the lifecycle services (change_state)"),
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
    _p("frame_source", "render", "render: synthetic frames from the stage's exposure positions (sim/exposure); "
       "topic: a camera driver's sensor_msgs/Image frames on image_topic, paired with stage/camera_trigger",
       choices=("render", "topic")),
    _p("publish_images", True, "publish rendered frames on camera/image_raw"),
    _p("image_topic", "camera/frames", "frame_source topic: the camera driver's image topic"),
    _p("pairing", "stamp", "frame_source topic: stamp pairs a frame with the trigger within pair_tolerance_s of "
       "its stamp (minus pair_offset_s); sequence pairs the n-th frame of a train with the n-th trigger",
       choices=("stamp", "sequence")),
    _p("pair_tolerance_s", 0.02, "stamp pairing: largest |frame stamp - pair_offset_s - trigger instant|; "
       "below half the frame period", positive=True, max=1.0),
    _p("pair_offset_s", 0.0, "stamp pairing: the camera's stamp minus the trigger instant, as known (latency, "
       "clock offset)", min=-10.0, max=10.0),
    _p("template_file", "", "the matcher's template cut from a camera frame (mems-ilc template); empty: the "
       "synthetic tip's"),
]

ESTIMATOR = [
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
    _p("first_input", "zero", "trial 1 input: zero (the paper), inverse (h^-1 of the reference) or "
       "model_inverse (eq. 1 inverted along the model's own response from rest, at the control rate in either mode)",
       choices=("zero", "inverse", "model_inverse")),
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
    _p("divergence_floor_um", 1.0, "the guard (growth, swings) acts only above this measured RMS: below it they are the camera's noise "
       "(0.22 um jitter and pixel noise), which a stage at its floor shows 3 trials in a row now and then",
       min=0.0, max=1e6),
    _p("wait_timeout_s", 10.0, "wall time to wait for a trial's data before declaring what is missing",
       positive=True),
    _p("commands_need_tag", False, "ilc/start and ilc/reset only as a tagged ilc/command message of the run (mems-ilc "
       "sets it): the Trigger services refuse, so no other process can restart or reset the run"),
    _p("autostart", False, "start the experiment by itself once the graph is connected (else call ilc/start)"),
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

# What a set at run time changes, node by node. Every other parameter a node declares is read-only
# while it runs (descriptor read_only; a set is refused with the reason), because it is read only
# when the node starts: the trial grid, the seed, the voltage limit, subscriptions, file names.
LIVE = {
    # the true stage is rebuilt from the next trial; the tick and its timer change at once
    "stage_node": {"true_gain", "true_shape_slope_per_v", "true_shape_pivot_v", "true_pole_rad_s",
                   "wear_per_trial", "contact_spread", "stage_gain_spread", "stage_shape_spread_per_v",
                   "stage_wear_spread", "exposure_s", "exposure_samples", "trigger_jitter_s",
                   "interlock_policy", "real_time_factor", "tick_s", "fast_tick_s"},
    # the camera (renderer and matcher) is rebuilt; the frame size and the image source stay
    "camera_node": {"um_per_px", "blur_sigma_px", "background_dn", "pattern_dn", "shot_noise_gain",
                    "read_noise_dn", "jitter_um", "score_threshold", "travel_min_um", "travel_max_um",
                    "search_margin_um", "drop_rate", "occlusion_rate", "publish_images"},
    "estimator_node": {p.name for p in ESTIMATOR},
    # the learner is rebuilt (what the run has learnt is kept); the state file stays where it was
    "ilc_node": {"experiment"} | {p.name for p in ILC} - {"state_file", "commands_need_tag"},
    "trial_recorder": set(),
}
for _node in GRAPH_NODES:  # the plot streams are switched on and off between two samples
    LIVE[_node].add("publish_plot_streams")

WHY_FIXED = {
    "v_max_v": "the voltage limits are fixed when the node starts",
    "seed": "a run's random streams are drawn from the seed it started with",
    "auth_key_file": "the run's key is loaded when the node starts",
    "model_file": "the model is read when the node starts",
    "model_gain_poly_um_per_v": "the model is read when the node starts",
    "model_pole_rad_s": "the model is read when the node starts",
    "model_v_valid_v": "the model is read when the node starts",
    "allow_unauthenticated": "the run's key is loaded when the node starts",
    "driver": "the driver is chosen when the node starts",
    "lifecycle_autostart": "it acts only when the node starts",
    "state_file": "the state file is chosen when the node starts",
    "commands_need_tag": "who may start and reset the run is fixed when the node starts",
    "bag_path": "the bag is created when the node starts",
    "record": "the recorder is part of the graph or not from the start",
    "record_images": "the recorded topics are subscribed when the node starts",
    "publish_plot_streams": "the recorded topics are subscribed when the node starts",
    "frame_source": "the frame source is subscribed when the node starts",
    "pairing": "the pairing of frames and triggers is set up when the node starts",
    "pair_tolerance_s": "the pairing of frames and triggers is set up when the node starts",
    "pair_offset_s": "the pairing of frames and triggers is set up when the node starts",
    "template_file": "the template is loaded when the node starts",
    "image_topic": "the frame source is subscribed when the node starts",
    "width_px": "the frame size and the array layout are fixed when the node starts",
    "height_px": "the frame size and the array layout are fixed when the node starts",
}
for _name in ("n_stages", "first_stage_index", "control_rate_hz", "camera_rate_hz", "ground_truth_rate_hz",
              "duration_s"):
    WHY_FIXED[_name] = "the trial grid is fixed when the node starts"

# parameters rclpy declares or reads itself: accepted in a parameter file, never "unknown"
ROS_PARAMS = ("use_sim_time", "start_type_description_service")


def is_ros_param(name: str) -> bool:
    return name in ROS_PARAMS or name == "qos_overrides" or name.startswith("qos_overrides.")


def node_schema(node: str) -> list[Param]:
    """Every parameter a node declares: the shared ones and its own."""
    return SHARED + SCHEMA[node]


def defaults(node: str) -> dict:
    return {p.name: list(p.default) if isinstance(p.default, list) else p.default for p in node_schema(node)}


def read_only(node: str, name: str) -> bool:
    """True when a run-time set of name on node cannot take effect (and is refused)."""
    return name not in LIVE[node]


def read_only_reason(node: str, name: str) -> str:
    return f"{name} is read-only while the node runs ({WHY_FIXED.get(name, 'it is read when the node starts')})"


def check_values(node: str, values: dict) -> dict:
    """Checked and coerced copy of values for node; ParamError names the first bad key."""
    table = {p.name: p for p in node_schema(node)}
    out = {}
    for key, value in values.items():
        if is_ros_param(key):
            continue
        if key not in table:
            raise ParamError(f"unknown parameter {key!r} for {node}")
        reason = table[key].check(value)
        if reason:
            raise ParamError(f"{node}: {reason}")
        out[key] = table[key].coerce(value)
    return out


def consistency_reason(shared: dict) -> str | None:
    """Cross-parameter rules the rates must obey; None when they hold."""
    f_i, f_c, f_g = shared["control_rate_hz"], shared["camera_rate_hz"], shared["ground_truth_rate_hz"]
    for name, ratio in (("control_rate_hz / camera_rate_hz", f_i / f_c),
                        ("control_rate_hz / ground_truth_rate_hz", f_i / f_g),
                        ("duration_s * camera_rate_hz", shared["duration_s"] * f_c)):
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            return f"{name} = {ratio:g} must be a whole number >= 1"
    return None


def check_consistency(shared: dict):
    reason = consistency_reason(shared)
    if reason:
        raise ParamError(reason)


def model_reason(values: dict) -> str | None:
    """The model (its file or keys) must be usable, and v_max_v inside its monotonic range."""
    try:
        m = model_mod.from_params(values)
    except model_mod.ModelError as exc:
        return str(exc)
    limit = m.monotonic_limit_v()
    if values["v_max_v"] > limit:
        return f"v_max_v must be <= {limit:g}, got {values['v_max_v']}: {V_MAX_REASON}"
    return None


def rules_reason(node: str, values: dict) -> str | None:
    """Rules between a node's parameters (beyond each one's range); None when they hold."""
    reason = consistency_reason(values) or model_reason(values)
    if reason:
        return reason
    if node == "camera_node" and not values["travel_max_um"] > values["travel_min_um"]:
        return (f"travel_max_um ({values['travel_max_um']}) must exceed travel_min_um "
                f"({values['travel_min_um']})")
    if node == "camera_node" and not values["pair_tolerance_s"] < 0.5 / values["camera_rate_hz"]:
        return (f"pair_tolerance_s ({values['pair_tolerance_s']}) must be below half the frame period "
                f"({0.5 / values['camera_rate_hz']:g} s), or a frame could pair with two triggers")
    if node == "estimator_node" and not values["beta_min"] < 1.0 < values["beta_max"]:
        return f"need beta_min < 1 < beta_max, got beta_min {values['beta_min']}, beta_max {values['beta_max']}"
    return None


def check_rules(node: str, values: dict):
    reason = rules_reason(node, values)
    if reason:
        raise ParamError(f"{node}: {reason}")


def from_schema(cls, values: dict | None = None, **fields):
    """A core parameter dataclass (TrueStageParams, EstimatorParams, CameraParams) from its node's values.

    cls names its node (SCHEMA_NODE) and the parameters whose names differ from its fields
    (SCHEMA_NAMES, field -> parameter). values: the node's parameters (missing ones take the
    schema's defaults); fields: values by field name on top. Everything is checked like a file.
    A field named `model` is the experiment's stage model (model.from_params), unless given.
    """
    node, names = cls.SCHEMA_NODE, cls.SCHEMA_NAMES
    own = [f.name for f in dataclasses.fields(cls)]
    given_model = fields.pop("model", None) if "model" in own else None
    full = defaults(node)
    if values:
        full.update({k: v for k, v in values.items() if k in full})
    for name, value in fields.items():
        if name not in own:
            raise ParamError(f"{cls.__name__} has no field {name!r}")
        full[names.get(name, name)] = value
    full = check_values(node, full)
    check_rules(node, full)
    kw = {name: full[names.get(name, name)] for name in own if name != "model"}
    if "model" in own:
        kw["model"] = given_model if given_model is not None else model_mod.from_params(full)
    return cls(**kw)


def _key_pattern(key: str):
    """A parameter file's node key as ROS 2 matches it against a node's full name: `/**` stands for
    any number of namespace levels, `*` for one name; a key without a leading / is under /."""
    key = key if key.startswith("/") else "/" + key
    out, i = "", 0
    while i < len(key):
        if key.startswith("/**", i):
            out, i = out + r"(/\w+)*", i + 3
        elif key[i] == "*":
            out, i = out + r"\w+", i + 1
        else:
            out, i = out + re.escape(key[i]), i + 1
    return re.compile(out)


def _full_name(namespace: str, node: str) -> str:
    namespace = "/" + namespace.strip("/") if namespace.strip("/") else ""
    return f"{namespace}/{node}"


def load_experiment(path: str, overrides: dict | None = None, namespace: str = "/") -> dict:
    """Read a ROS 2 parameter file: {node: {param: value}} with shared keys merged and checked.

    The blocks that apply to each node are those whose key matches the node's full name in
    namespace, as in ROS 2 (`/**`, `/**/stage_node`, `stage_node` for / only), later blocks
    over earlier ones. A relative model_file is taken relative to the file's directory.
    """
    try:
        with open(path) as fh:
            doc = yaml.safe_load(fh)
    except (OSError, yaml.YAMLError) as exc:
        raise ParamError(f"cannot read parameter file {path}: {exc}") from exc
    if not isinstance(doc, dict):
        raise ParamError(f"{path}: not a ROS 2 parameter file (expected a mapping of node names)")
    shared_names = {p.name for p in SHARED}
    blocks = []  # (key, node or None for every node, pattern, values) in file order
    for key, block in doc.items():
        key = str(key)
        name = key.rstrip("/").split("/")[-1]
        if "*" in name:
            name = None
        elif name not in NODES:
            raise ParamError(f"{path}: unknown node {key!r} (known: /**, {', '.join(NODES)}, "
                             f"each also as /**/name)")
        if not isinstance(block, dict) or set(block) != {"ros__parameters"}:
            raise ParamError(f"{path}: block {key!r} must hold exactly one 'ros__parameters' mapping")
        values = dict(block["ros__parameters"] or {})
        if name is None:
            for k in values:
                if k not in shared_names and not is_ros_param(k):
                    raise ParamError(f"{path}: unknown shared parameter {k!r} in {key} "
                                     f"(shared: {', '.join(sorted(shared_names))})")
        else:
            check_values(name, values)  # a block for another namespace is checked too
        blocks.append((key, name, _key_pattern(key), values))
    out = {}
    for node in NODES:
        full = _full_name(namespace, node)
        mine = [b for b in blocks if b[1] in (None, node) and b[2].fullmatch(full)]
        missed = [b[0] for b in blocks if b[1] == node and b not in mine]
        if missed and not any(b[1] == node for b in mine):
            raise ParamError(f"{path}: no block applies to {full} (its block {missed[0]!r} is for another "
                             f"namespace; use /**/{node} for any)")
        merged = {}
        for b in mine:
            merged.update(b[3])
        values = defaults(node)
        values.update(check_values(node, merged))
        if overrides:
            values.update(check_values(node, {k: v for k, v in overrides.items() if k in values}))
        if values["model_file"] and not os.path.isabs(values["model_file"]):
            # a model file named in an experiment file lives next to it
            values["model_file"] = os.path.normpath(os.path.join(os.path.dirname(os.path.abspath(path)),
                                                                 values["model_file"]))
        check_rules(node, values)
        out[node] = values
    return out
