"""A real camera's input: encodings, pairing of frames with triggers, the cut template, the image scale,
and experiment D through the graph with the stand-in camera against the rendered path."""
import os

import cv2
import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticStatus
from sensor_msgs.msg import Image, JointState
from std_msgs.msg import Header

from conftest import RosHarness, config_dir, small_params, tagged
from mems_ilc_ros import standin_camera as sc
from mems_ilc_ros import wire
from mems_ilc_ros.cli import main as cli_main
from mems_ilc_ros.core.build import camera_from_params
from mems_ilc_ros.core.params import ParamError, check_rules, defaults
from mems_ilc_ros.core.rng import stream
from mems_ilc_ros.core.vision import (CutTemplate, TriggerPairing, VisionError, calibrate_um_per_px,
                                      gray_frame)

MS = 1_000_000
D = os.path.join(config_dir(), "paper_d_sine4hz_kf_beta.yaml")


# ---------------------------------------------------------------- encodings
def test_the_four_encodings_become_the_matchers_gray():
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 256, (6, 5, 3), dtype=np.uint8)
    expect = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(int)
    for enc, img in (("rgb8", rgb), ("bgr8", rgb[..., ::-1])):
        m = wire.image_msg(img, 0, encoding=enc)
        got = wire.image_array(m).astype(int)
        assert got.shape == (6, 5) and np.abs(got - expect).max() <= 1  # BT.601, rounded
    mono = rng.integers(0, 256, (6, 5), dtype=np.uint8)
    assert np.array_equal(wire.image_array(wire.image_msg(mono, 0)), mono)
    m16 = (mono.astype(np.uint16) * 257)  # v * 257 is exactly v after v * 255 / 65535
    assert np.array_equal(wire.image_array(wire.image_msg(m16, 0, encoding="mono16")), mono)
    be = m16.astype(">u2").tobytes()
    assert np.array_equal(gray_frame(be, 6, 5, 10, "mono16", bigendian=True), mono)
    padded = np.zeros((6, 8), np.uint8)
    padded[:, :5] = mono
    assert np.array_equal(gray_frame(padded.tobytes(), 6, 5, 8, "mono8"), mono)  # rows with padding


def test_other_encodings_and_short_data_are_refused_in_one_line():
    m = wire.image_msg(np.zeros((4, 4), np.uint8), 0)
    m.encoding = "yuv422"
    with pytest.raises(wire.WireError, match="yuv422.*not one of mono8, mono16, rgb8, bgr8"):
        wire.image_array(m)
    with pytest.raises(VisionError, match="shorter"):
        gray_frame(b"\0" * 10, 4, 4, 4, "mono8")


# ---------------------------------------------------------------- pairing
def _triggers(first_ns, count, trial=1, period=100 * MS):
    return [({"run": "1", "trial": str(trial), "attempt": "1", "frame": str(f)}, first_ns + f * period)
            for f in range(count)]


def test_stamp_pairing_takes_a_frame_within_the_tolerance_whatever_comes_first():
    p = TriggerPairing("stamp", 100 * MS, 20, tolerance_ns=5 * MS, offset_ns=4 * MS)
    trig = _triggers(1000 * MS, 6)
    out = p.frame(1004 * MS + 700_000, "f0")            # a frame before its trigger waits for it
    out += p.trigger(*trig[0])
    out += p.trigger(*trig[1])
    out += p.frame(1100 * MS + 3 * MS, "f1")
    out += p.frame(1100 * MS + 5 * MS, "f1 again")      # a second frame for one trigger: doubled
    out += p.trigger(*trig[2])                           # no frame comes for trigger 2
    out += p.trigger(*trig[3])
    out += p.frame(1304 * MS, "f3")
    out += p.frame(1300 * MS + 20 * MS, "stray")         # 16 ms past the expected stamp: no trigger
    out += p.trigger(*trig[4])
    assert [(int(x.meta["frame"]), x.frame, x.t_ns) for x in out] == [
        (0, "f0", 1000 * MS), (1, "f1", 1100 * MS), (3, "f3", 1300 * MS)]
    assert p.counts == {"paired": 3, "frames_unpaired": 1, "frames_doubled": 1, "triggers_without_frame": 1}


def test_sequence_pairing_numbers_frames_by_their_own_clock_within_each_train():
    p = TriggerPairing("sequence", 100 * MS, 5)
    out = []
    for trial, t0, clock in ((1, 1000 * MS, 77_777_777_000), (2, 4000 * MS, 80_777_777_000)):
        for meta, t in _triggers(t0, 5, trial):
            out += p.trigger(meta, t)
        for f in range(5):
            if (trial, f) != (1, 2):                     # a frame lost inside a train shifts nothing
                out += p.frame(clock + f * 100 * MS + (f % 2) * 3 * MS, (trial, f))
    out += p.trigger({"run": "1", "trial": "3", "attempt": "1", "frame": "0"}, 7000 * MS)
    out += p.frame(83_777_777_000, (3, 0))
    assert [(int(x.meta["trial"]), int(x.meta["frame"])) for x in out] == [x.frame for x in out]
    assert len(out) == 10 and p.counts["frames_unpaired"] == 0 and p.counts["frames_doubled"] == 0
    assert p.counts["triggers_without_frame"] == 1       # trial 1's frame 2


def test_a_tolerance_of_half_the_frame_period_or_more_is_refused():
    values = dict(defaults("camera_node"), pair_tolerance_s=0.05)
    with pytest.raises(ParamError, match="pair_tolerance_s .* below half the frame period"):
        check_rules("camera_node", values)
    check_rules("camera_node", dict(values, pair_tolerance_s=0.049))


# ---------------------------------------------------------------- template and scale
def _rest_bag(tmp_path, s, frames=20):
    bag = str(tmp_path / "rest_bag")
    sc.write_bag(bag, sc.rest_frames(s, frames))
    return bag


def test_template_cut_from_a_bag_or_a_png_and_loaded_by_camera_node(tmp_path, capsys):
    s = sc.StandinSettings()
    bag = _rest_bag(tmp_path, s, 3)
    png = str(tmp_path / "rest.png")
    cv2.imwrite(png, cv2.cvtColor(sc.rest_frames(s, 1)[0][1], cv2.COLOR_RGB2BGR))
    roi = ",".join(map(str, s.tip_roi()))
    assert cli_main(["template", bag, "--roi", roi, "--out", str(tmp_path / "a.npz")]) == 0
    assert cli_main(["template", png, "--roi", roi, "--out", str(tmp_path / "b.npz")]) == 0
    a, b = CutTemplate.load(str(tmp_path / "a.npz")), CutTemplate.load(str(tmp_path / "b.npz"))
    assert np.array_equal(a.template, b.template) and a.origin_px == b.origin_px == tuple(map(float, s.tip_roi()[:2]))
    assert cli_main(["template", bag, "--roi", "0,0,9999,5", "--out", str(tmp_path / "c.npz")]) == 2
    assert cli_main(["template", bag, "--roi", roi, "--topic", "other", "--out", str(tmp_path / "c.npz")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "does not lie inside the 384x128 frame" in err[0] and "/camera/frames" in err[1]
    assert not os.path.exists(tmp_path / "c.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a template")
    p = dict(defaults("camera_node"), width_px=s.width_px, height_px=s.height_px,
             template_file=str(tmp_path / "junk.npz"))
    with pytest.raises(VisionError, match="not a template written by mems-ilc template"):
        camera_from_params(p)


def test_the_cut_template_measures_the_standin_tip_to_its_noise(tmp_path):
    s = sc.StandinSettings()
    path = str(tmp_path / "t.npz")
    assert cli_main(["template", _rest_bag(tmp_path, s), "--roi", ",".join(map(str, s.tip_roi())),
                     "--frames", "20", "--out", path]) == 0
    p = dict(defaults("camera_node"), width_px=s.width_px, height_px=s.height_px, template_file=path)
    cam = camera_from_params(p)
    xs = np.linspace(-2.0, 70.0, 40)
    err = []
    for k, x in enumerate(xs):
        img = wire.image_array(wire.image_msg(sc.draw(s, np.full((1, 5), x), stream(3, "t", k)), 0, encoding="rgb8"))
        m = cam.matcher.match(img)
        assert m.accepted[0]
        err.append(m.x_um[0] - x)
    err = np.array(err)
    # the scene jitter (0.22 um) is the noise; the rest place is averaged over 20 frames (0.05 um)
    assert abs(err.mean()) < 0.15 and 0.1 < err.std() < 0.35


def test_a_template_cut_from_one_device_of_an_array_finds_every_device(tmp_path):
    # four rendered devices; the template is cut (from a PNG, with an ROI) around the first device at rest
    p = dict(defaults("camera_node"), n_stages=4, width_px=1280, height_px=256)
    synthetic = camera_from_params(p)
    m0 = synthetic.matcher
    th, tw = m0.template.shape
    left, top = (int(v) for v in synthetic.rest_px[0] + (m0._tx, m0._ty))
    png = str(tmp_path / "rest.png")
    cv2.imwrite(png, synthetic.renderer.render(np.zeros((4, 1)), noise=False)[0])
    path = str(tmp_path / "tip.npz")
    assert cli_main(["template", png, "--roi", f"{left},{top},{tw},{th}", "--out", path]) == 0
    cut = camera_from_params(dict(p, template_file=path))
    rng = np.random.default_rng(5)
    diffs = []
    for k in range(30):
        x = rng.uniform(-2.0, 70.0, 4)
        frame = cut.renderer.render(np.repeat(x[:, None], 5, axis=1), stream(7, "array", k))[0]
        a, b = cut.matcher.match(frame), m0.match(frame)
        assert a.accepted.all() and b.accepted.all()
        diffs.append(a.x_um - b.x_um)
        assert np.abs(a.x_um - x).max() < 1.0  # every device, not only the one the template came from
    diffs = np.array(diffs)
    # the cut tip is the synthetic one rendered at a whole-pixel rest place: the two agree far inside the noise
    assert np.abs(diffs).max() < 0.01, np.abs(diffs).max()


def test_um_per_px_from_a_known_move(tmp_path, capsys):
    s = sc.StandinSettings(um_per_px=0.41, rest_px=(110.0, 61.0))
    frames = [draw for draw in (sc.draw(s, np.full((1, 5), x), stream(5, "cal", i)) for i, x in enumerate((0.0, 60.0)))]
    paths = []
    for i, f in enumerate(frames):
        paths.append(str(tmp_path / f"pos{i}.png"))
        cv2.imwrite(paths[-1], cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    t = str(tmp_path / "t.npz")
    assert cli_main(["template", paths[0], "--roi", ",".join(map(str, s.tip_roi())), "--out", t]) == 0
    out = str(tmp_path / "scale.yaml")
    assert cli_main(["calibrate", paths[0], paths[1], "--distance-um", "60", "--template", t, "--out", out]) == 0
    from mems_ilc_ros.core.params import load_experiment
    upp = load_experiment(out)["camera_node"]["um_per_px"]
    assert abs(upp / 0.41 - 1) < 0.012  # two frames' vibration (0.22 um each) over 60 um
    with pytest.raises(VisionError, match="too little"):
        calibrate_um_per_px(cv2.cvtColor(frames[0], cv2.COLOR_RGB2GRAY), cv2.cvtColor(frames[0], cv2.COLOR_RGB2GRAY),
                            CutTemplate.load(t).template, 60.0)


# ---------------------------------------------------------------- camera_node on a driver's topic
def test_camera_node_pairs_a_jittered_driver_and_reports_what_it_could_not(tmp_path):
    from mems_ilc_ros.camera_node import CameraNode
    p = small_params(camera_node__frame_source="topic", camera_node__pair_tolerance_s=0.005,
                     camera_node__pair_offset_s=0.004)
    with RosHarness(tmp_path, p) as h:
        cam = h.add(CameraNode(context=h.context))
        peer = h.node("peer")
        meas, status = [], []
        peer.create_subscription(JointState, "camera/measurement", meas.append, wire.STREAM_QOS)
        peer.create_subscription(DiagnosticStatus, "camera/status", status.append, wire.STATUS_QOS)
        trig = peer.create_publisher(Header, "stage/camera_trigger", wire.STREAM_QOS)
        img = peer.create_publisher(Image, "camera/frames", wire.SENSOR_QOS)
        h.spin_until(lambda: img.get_subscription_count() > 0 and trig.get_subscription_count() > 0, 5)
        cp = p["camera_node"]
        for f, (x, dt_ms, enc) in enumerate(((30.0, 3.2, "rgb8"), (31.0, 4.9, "bgr8"), (32.0, 12.0, "mono8"),
                                            (33.0, 4.0, "mono16"))):
            t = 2_000_000_000 + f * 100 * MS
            trig.publish(tagged(wire.trigger_msg, {"run": 1, "trial": 1, "attempt": 1, "frame": f}, t))
            h.spin_until(lambda: False, 0.05)
            gray = camera_from_params(cp).frame(np.full((1, 1), x), 1, f)
            frame = {"rgb8": np.repeat(gray[..., None], 3, 2), "bgr8": np.repeat(gray[..., None], 3, 2),
                     "mono8": gray, "mono16": gray.astype(np.uint16) * 257}[enc]
            img.publish(wire.image_msg(frame, t + int(dt_ms * MS), encoding=enc))
            h.spin_until(lambda: False, 0.05)
        bad = wire.image_msg(gray, t)
        bad.encoding = "bayer_rggb8"
        img.publish(bad)
        trig.publish(tagged(wire.trigger_msg, {"run": 1, "trial": 1, "attempt": 1, "frame": 4}, t + 100 * MS))
        assert h.spin_until(lambda: len(meas) == 3 and cam.refused["encoding"] == 1, 5)
        got = [wire.parse_measurement(m) for m in meas]
        assert [int(m["frame"]) for m, *_ in got] == [0, 1, 3]              # frame 2: 8 ms late, unpaired
        assert [t for _, t, _, _ in got] == [2_000_000_000 + f * 100 * MS for f in (0, 1, 3)]  # trigger stamps
        assert all(abs(x[0] - (30.0 + int(m["frame"]))) < 1.0 for m, _, x, _ in got)
        assert h.spin_until(lambda: status and wire.status_values(status[-1]).get("refused_encoding") == "1", 3)
        v = wire.status_values(status[-1], key=h.key)
        assert (v["pair_paired"], v["pair_frames_unpaired"], v["pair_triggers_without_frame"]) == ("3", "1", "1")
        assert status[-1].level == wire.WARN


# ---------------------------------------------------------------- D through the graph with the stand-in
# Measured over seeds 0-9 (README, Real camera input; 384x128 frames): the total RMS at 100 Hz averaged
# over D's last 5 trials is 0.300 +- 0.021 um rendered and 0.303 +- 0.011 um with the stand-in camera (std
# over the seeds); one seed's two paths differ by 0.004 +- 0.024 um (at most 0.052), their final betas by
# -0.0026 +- 0.003 (at most 0.0063). The tolerances are about three standard deviations of that difference;
# a broken template, scale or pairing costs far more (an unlearnt trial 3 is at 11 um).
LAST5_RMS_TOLERANCE_UM = 0.075
BETA_TOLERANCE = 0.012


def test_experiment_d_with_the_standin_camera_agrees_with_the_rendered_frames(tmp_path):
    from mems_ilc_ros.core.runner import run_core
    template = sc.standin_template(sc.StandinSettings(), str(tmp_path))
    s = sc.StandinSettings(seed=3)
    rendered = run_core(sc.experiment(D, 3, s))
    standin = sc.StandinRun(sc.experiment(D, 3, s), s, template).run(str(tmp_path / "run"))
    assert len(standin["trials"]) == 15 and standin["standin_frames"] >= 15 * 20
    assert not standin.get("refused")                   # every frame paired, none refused
    last5 = [np.mean([t["rms_100hz_um"] for t in run["trials"][-5:]]) for run in (rendered, standin)]
    assert abs(last5[1] - last5[0]) < LAST5_RMS_TOLERANCE_UM
    assert abs(standin["final"]["beta"] - rendered["final"]["beta"]) < BETA_TOLERANCE


def test_unpaired_frames_reach_the_metrics_and_summary(tmp_path):
    template = sc.standin_template(sc.StandinSettings(), str(tmp_path))
    s = sc.StandinSettings(seed=1)
    p = sc.experiment(D, 1, s, trials=1)
    p["ilc_node"]["wait_timeout_s"], p["estimator_node"]["trial_timeout_s"] = 20.0, 5.0  # frames will be missing
    # a tolerance of one standard deviation of the stand-in's stamp jitter: about a third of the frames unpaired
    run = sc.StandinRun(p, s, template, camera={"pair_offset_s": 0.004, "pair_tolerance_s": 0.0007})
    summary = run.run(str(tmp_path / "run"))
    unpaired = summary["refused"]["ilc_camera_frames_unpaired"]
    assert 0 < unpaired < summary["standin_frames"] / 2
    assert summary["trials"][-1]["refused_camera_frames_unpaired"] == unpaired
    assert summary["trials"][-1]["refused_camera_triggers_without_frame"] == unpaired


def test_sequence_pairing_needs_no_common_clock_and_pairs_as_the_stamps_do(tmp_path):
    """A camera clock 37 s off the trigger's: by sequence, every frame pairs with the trigger it
    belongs to, so the run equals the stamp-paired run of a camera 4 ms off, figure for figure."""
    template = sc.standin_template(sc.StandinSettings(), str(tmp_path))
    runs = []
    for offset_s, camera in ((0.004, {"pairing": "stamp"}), (37.0, {"pairing": "sequence"})):
        s = sc.StandinSettings(seed=2, offset_s=offset_s)
        run = sc.StandinRun(sc.experiment(D, 2, s, trials=3), s, template, camera=camera)
        runs.append(run.run(str(tmp_path / camera["pairing"])))
    stamp, sequence = runs
    assert not stamp.get("refused") and not sequence.get("refused")
    assert [t["rms_100hz_um"] for t in sequence["trials"]] == [t["rms_100hz_um"] for t in stamp["trials"]]
    assert sequence["final"]["beta"] == stamp["final"]["beta"]


def test_a_bag_whose_image_topic_has_no_message_says_so(tmp_path):
    """The recorder makes a topic before the trials: with record_images on and no frame published, the
    bag lists camera/image_raw with no message; a template from it is refused in one line."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore
    from mems_ilc_ros.camera_tools import read_frame
    from mems_ilc_ros.core.vision import VisionError
    with Writer(tmp_path / "bag", version=9, storage_plugin=StoragePlugin.MCAP) as w:
        w.add_connection("/camera/image_raw", "sensor_msgs/msg/Image", typestore=get_typestore(Stores.ROS2_JAZZY))
    with pytest.raises(VisionError, match="holds 0 frames, no frame 0"):
        read_frame(str(tmp_path / "bag"))
