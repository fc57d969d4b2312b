"""A stand-in for a lab's camera driver: what a real camera would see of the simulated stage.

It reads what the simulated stage publishes for the renderer (sim/exposure: the tips' positions over
each exposure), draws its own picture of the tips (a dark disc on a beam, in colour, on a lit
background: nothing like the renderer's bright paddle on black), and publishes it as rgb8 on
camera/frames, stamped by its own clock: the trigger instant plus a fixed offset and a jitter.
camera_node with frame_source topic matches these frames against a template cut from them
(mems-ilc template) and pairs them with stage/camera_trigger, exactly as it would a real camera's.

It lives in the package, not in test/, because the README's comparison (`python -m
mems_ilc_ros.standin_camera`) runs it as well as the tests do, and because a lab can drive its
camera_node settings (pairing, template, scale) against it before the camera is connected.
Its settings are a dataclass, not ROS parameters: it is an instrument, not a node of an experiment.
"""
from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import dataclass, field

import numpy as np
from rclpy.node import Node
from scipy.special import erf

from . import wire
from .core.rng import stream


@dataclass(frozen=True)
class StandinSettings:
    width_px: int = 384
    height_px: int = 128
    um_per_px: float = 0.35
    rest_px: tuple = (120.0, 61.0)     # (column, row) of the disc's centre with the tip at rest
    offset_s: float = 0.004            # its stamp minus the trigger instant
    stamp_jitter_s: float = 0.0007     # std of the stamp's jitter (clipped to 3 std)
    scene_jitter_um: float = 0.22      # std of a common offset of the scene per frame (vibration), x and y
    noise_dn: float = 2.0              # pixel noise per channel
    blur_px: float = 1.2               # edge softness
    seed: int = 0

    def tip_roi(self, margin_px: int = 8) -> tuple:
        """(x, y, w, h) of the tip at rest: the disc, its bright dot and a piece of the beam."""
        r = int(np.ceil(5.0 / self.um_per_px)) + margin_px
        cx, cy = int(round(self.rest_px[0])), int(round(self.rest_px[1]))
        return cx - 2 * r, cy - r, 3 * r, 2 * r


def _edge(d_um, soft_um):
    """0 outside, 1 inside: d_um the signed distance into the shape, smoothed over soft_um."""
    return 0.5 * (1.0 + erf(d_um / (np.sqrt(2.0) * soft_um)))


def draw(s: StandinSettings, exposure_um, rng: np.random.Generator) -> np.ndarray:
    """rgb8 frame (H, W, 3) of the tip at the exposure positions exposure_um (1, M), um from rest
    (one device: an array's layout is camera_node's, which the stand-in does not know)."""
    upp = s.um_per_px
    exposure_um = np.atleast_2d(np.asarray(exposure_um, dtype=float))
    if exposure_um.shape[0] != 1:
        raise ValueError(f"the stand-in camera draws one device, got positions of {exposure_um.shape[0]}")
    jitter = rng.standard_normal(2) * s.scene_jitter_um
    ys, xs = np.mgrid[0:s.height_px, 0:s.width_px].astype(float)
    lit = np.stack([175.0 - 40.0 * xs / s.width_px, np.full_like(xs, 150.0), 110.0 + 40.0 * ys / s.height_px], -1)
    dark, dot = np.zeros(xs.shape), np.zeros(xs.shape)
    soft, half = s.blur_px * upp, int(np.ceil(12.0 / upp))
    for samples in exposure_um:
        row = int(round(s.rest_px[1]))
        band = slice(max(row - half, 0), max(row + half, 0))   # the rows the device can darken
        for x_um in samples:  # motion blur: the mean over the exposure
            cx = (xs[band] - s.rest_px[0]) * upp - x_um - jitter[0]   # um right of the disc's centre
            cy = (ys[band] - row) * upp - jitter[1]
            disc = _edge(5.0 - np.hypot(cx, cy), soft)
            beam = _edge(1.6 - np.abs(cy), soft) * _edge(-cx, soft)
            dark[band] += np.maximum(disc, beam) / len(samples)
            dot[band] += np.exp(-((cx - 1.8) ** 2 + cy ** 2) / (2 * 1.1 ** 2)) * disc / len(samples)
    img = lit * (1.0 - dark[..., None] * np.array([0.78, 0.62, 0.45])) + dot[..., None] * np.array([70.0, 95.0, 30.0])
    img += rng.standard_normal(img.shape) * s.noise_dn
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def stamp_ns(s: StandinSettings, trigger_ns: int, rng: np.random.Generator) -> int:
    """The camera's stamp of the frame triggered at trigger_ns: its own clock's offset and jitter."""
    jitter = float(np.clip(rng.standard_normal(), -3.0, 3.0)) * s.stamp_jitter_s
    return int(trigger_ns + round((s.offset_s + jitter) * 1e9))


class StandinCamera(Node):
    """Publishes draw()'s frame on camera/frames for every frame of a sim/exposure message."""

    def __init__(self, settings: StandinSettings, key: bytes | None = None, **kwargs):
        super().__init__("standin_camera", **kwargs)
        self.s, self.key, self.frames, self.refused = settings, key, 0, 0
        self.pub = wire.publisher(self, "camera/frames")
        self.sub = wire.subscribe(self, "sim/exposure", self._on_exposure)

    def connected(self) -> bool:
        return self.pub.get_subscription_count() > 0 and self.sub.get_publisher_count() > 0

    def _on_exposure(self, msg):
        try:
            meta, x_um = wire.parse_series(msg, wire.UM, key=self.key)
            trial = wire.meta_int(meta, "trial")
            t0_ns, rate_hz = wire.meta_int(meta, "t0_ns"), wire.meta_float(meta, "rate_hz")
            exposures = wire.split_exposures(meta, x_um)
        except wire.WireError:
            self.refused += 1
            return
        for frame, x in exposures:
            trigger = t0_ns + int(round(frame * 1e9 / rate_hz))
            rng = stream(self.s.seed, "standin-camera", trial, frame, int(meta.get("attempt", 1)))
            img = draw(self.s, x, rng)
            self.pub.publish(wire.image_msg(img, stamp_ns(self.s, trigger, rng), "standin_camera", "rgb8"))
            self.frames += 1


def write_bag(path: str, frames, topic: str = "camera/frames", encoding: str = "rgb8"):
    """An MCAP bag of frames [(t_ns, array)] on topic, as a camera driver's recording holds them."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore
    ts = get_typestore(Stores.ROS2_JAZZY)
    Image, Header, Time = (ts.types[n] for n in ("sensor_msgs/msg/Image", "std_msgs/msg/Header",
                                                  "builtin_interfaces/msg/Time"))
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conn = w.add_connection("/" + topic.lstrip("/"), Image.__msgtype__, typestore=ts)
        for t_ns, img in frames:
            m = wire.image_msg(img, t_ns, "standin_camera", encoding)
            sec, nsec = divmod(int(t_ns), 1_000_000_000)
            msg = Image(header=Header(stamp=Time(sec=sec, nanosec=nsec), frame_id=m.header.frame_id),
                        height=m.height, width=m.width, encoding=m.encoding, is_bigendian=0, step=m.step,
                        data=np.frombuffer(bytes(m.data), np.uint8))
            w.write(conn, int(t_ns), ts.serialize_cdr(msg, Image.__msgtype__))


def rest_frames(s: StandinSettings, count: int = 3) -> list:
    """[(t_ns, rgb8 frame)] of the tips at rest, 0.1 s apart (what the camera sees at 0 V)."""
    return [(1_000_000_000 + k * 100_000_000, draw(s, np.zeros((1, 5)), stream(s.seed, "standin-rest", k)))
            for k in range(count)]


@dataclass
class StandinRun:
    """Experiment params run through the graph with the stand-in camera feeding camera_node."""

    params: dict
    settings: StandinSettings
    template_file: str
    domain_id: int | None = None
    camera: dict = field(default_factory=dict)   # more camera_node parameters (pairing, ...)

    def run(self, run_dir: str) -> dict:
        from .graph import GraphError, GraphRun
        if self.params["camera_node"]["n_stages"] != 1:
            raise ValueError("the stand-in camera draws one device: run it with n_stages 1")
        params = {k: dict(v) for k, v in self.params.items()}
        params["camera_node"].update(frame_source="topic", image_topic="camera/frames",
                                     template_file=os.path.abspath(self.template_file), **self.camera)
        g = GraphRun(params, run_dir=run_dir, domain_id=self.domain_id, record=False)
        try:
            g.start()
            cam = StandinCamera(self.settings, key=g.key, context=g.ctx)
            g.nodes.insert(0, cam)      # destroyed with the graph's nodes
            g.executor.add_node(cam)
            end = time.monotonic() + 20.0
            while not cam.connected() and time.monotonic() < end:
                g.executor.spin_once(timeout_sec=0.05)
            if not cam.connected():
                raise GraphError("the stand-in camera did not connect to camera_node and stage_node")
            summary = g.play()
            summary["standin_frames"] = cam.frames
        finally:
            problems = g.close()
        if problems:
            raise GraphError("; ".join(problems))
        return summary


FIGURES = ("rms_100hz_um", "rms_estimator_um", "beta")  # of the final trial; last5: rms_100hz_um, last 5 trials


def standin_template(s: StandinSettings, out_dir: str, frames: int = 20) -> str:
    """The template cut from the stand-in's frames at rest (a bag of them) by `mems-ilc template`."""
    from .cli import main as cli_main
    bag, path = os.path.join(out_dir, "rest_frames_bag"), os.path.join(out_dir, "standin_template.npz")
    write_bag(bag, rest_frames(s, frames))
    if cli_main(["template", bag, "--roi", ",".join(map(str, s.tip_roi())), "--frames", str(frames),
                 "--out", path]) != 0:
        raise RuntimeError("mems-ilc template failed")
    return path


PATIENT_S = 60.0  # wall-time waits of a stand-in run: its frames cost more than rendered ones on a loaded machine


def experiment(config: str, seed: int, s: StandinSettings, trials: int | None = None) -> dict:
    """The experiment's params with the stand-in's frame size (the rendered path uses the same), and waits
    for missing data (wall time; nothing changes while nothing is missing) of PATIENT_S."""
    from .core.params import load_experiment
    p = load_experiment(config, {"seed": seed})
    p["camera_node"].update(width_px=s.width_px, height_px=s.height_px, um_per_px=s.um_per_px)
    p["ilc_node"]["wait_timeout_s"] = p["estimator_node"]["trial_timeout_s"] = PATIENT_S
    if trials:
        p["ilc_node"]["trials"] = trials
    return p


def compare(config: str, seeds, out_dir: str, trials: int | None = None, domain_id: int | None = None,
            rest_frames: int = 20) -> dict:
    """The experiment rendered (core) and through the graph with the stand-in camera, seed by seed."""
    from .core.runner import run_core
    os.makedirs(out_dir, exist_ok=True)
    template = standin_template(StandinSettings(), out_dir, rest_frames)
    rows = []
    for seed in seeds:
        s = StandinSettings(seed=seed)
        rendered = run_core(experiment(config, seed, s, trials))
        standin = StandinRun(experiment(config, seed, s, trials), s, template, domain_id).run(
            os.path.join(out_dir, f"standin_seed{seed}"))
        rows.append({"seed": seed, "rendered": [t["rms_100hz_um"] for t in rendered["trials"]],
                     "standin": [t["rms_100hz_um"] for t in standin["trials"]],
                     **{f"rendered_{k}": rendered["final"][k] for k in FIGURES},
                     **{f"standin_{k}": standin["final"][k] for k in FIGURES},
                     "rendered_last5": float(np.mean([t["rms_100hz_um"] for t in rendered["trials"][-5:]])),
                     "standin_last5": float(np.mean([t["rms_100hz_um"] for t in standin["trials"][-5:]])),
                     "standin_refused": standin.get("refused", {})})
    out = {"config": config, "seeds": list(seeds), "rest_frames": rest_frames, "rows": rows}
    for k in FIGURES + ("last5",):
        for path in ("rendered", "standin"):
            v = np.array([r[f"{path}_{k}"] for r in rows])
            out[f"{path}_{k}_mean"] = float(v.mean())
            out[f"{path}_{k}_std"] = float(v.std(ddof=1)) if len(v) > 1 else 0.0
    with open(os.path.join(out_dir, "standin_comparison.json"), "w") as f:
        json.dump(out, f, indent=1)
    plot(out, os.path.join(out_dir, "standin_comparison.png"))
    return out


def plot(out: dict, path: str):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 4))
    for i, r in enumerate(out["rows"]):
        j = np.arange(1, len(r["rendered"]) + 1)
        ax.semilogy(j, r["rendered"], color="C0", alpha=0.6, label="rendered frames" if i == 0 else None)
        ax.semilogy(j, r["standin"], color="C3", alpha=0.6, ls="--", label="stand-in camera (rgb8, own clock, "
                    "cut template)" if i == 0 else None)
    ax.set_xlabel("trial")
    ax.set_ylabel("total RMS error at 100 Hz (um)")
    ax.set_title(f"{os.path.basename(out['config'])}: {len(out['rows'])} seeds")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description="an experiment with rendered frames beside the stand-in camera")
    ap.add_argument("--config", default=os.path.join("config", "experiments", "paper_d_sine4hz_kf_beta.yaml"))
    ap.add_argument("--seeds", default="0,1,2,3,4")
    ap.add_argument("--trials", type=int, default=None)
    ap.add_argument("--rest-frames", type=int, default=20, help="frames at rest the template's place is averaged over")
    ap.add_argument("--out", required=True)
    ns = ap.parse_args(argv)
    out = compare(ns.config, [int(v) for v in ns.seeds.split(",")], ns.out, ns.trials, rest_frames=ns.rest_frames)
    for k in FIGURES + ("last5",):
        print(f"{k:18s} rendered {out[f'rendered_{k}_mean']:.4f} +- {out[f'rendered_{k}_std']:.4f}   "
              f"stand-in {out[f'standin_{k}_mean']:.4f} +- {out[f'standin_{k}_std']:.4f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
