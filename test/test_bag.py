"""Recorded bags: independent readers, message counts, summary round trip, a killed run."""
import json
import os
import signal
import subprocess
import sys
import time
from collections import Counter

import pytest

from conftest import small_params
from mems_ilc_ros.core.rates import Rates, tick_steps
from mems_ilc_ros.graph import run_graph
from mems_ilc_ros.bag import read_bag, summary_from_bag
from mems_ilc_ros.report import report


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    d = tmp_path_factory.mktemp("run")
    p = small_params(trials=3, seed=5)
    summary = run_graph(p, run_dir=str(d), record=True)
    (d / "summary.json").write_text(json.dumps(summary))
    return d, p, summary


def _expected_counts(p):
    ip = p["ilc_node"]
    rates = Rates.from_params(ip)
    trials = ip["trials"]
    step = tick_steps(dict(p["stage_node"], control_rate_hz=ip["control_rate_hz"]), rates)
    ticks = -(-rates.steps // step)
    # a tick's frames in one sim/exposure message: the ticks that hold a trigger (the last also k = K)
    spans = [(k0, min(k0 + step, rates.steps) + (k0 + step >= rates.steps)) for k0 in range(0, rates.steps, step)]
    exposures = sum(any(a <= f < b for f in rates.frame_steps) for a, b in spans)
    assert exposures < len(rates.frame_steps)  # the test's ticks hold more than one frame
    return {"/ilc/feedforward": trials, "/ilc/reference": 1, "/stage/applied_voltage": trials * ticks,
            "/stage/ground_truth": trials * ticks, "/camera/measurement": trials * len(rates.frame_steps),
            "/stage/camera_trigger": trials * len(rates.frame_steps), "/sim/exposure": trials * exposures,
            "/stage/trial_done": trials, "/estimator/estimate": trials, "/estimator/beta": trials,
            "/estimator/mean_residual": trials, "/ilc/metrics": trials, "/clock": trials * ticks}


def test_bag_layout_and_counts_with_mcap_readers(recorded):
    d, p, _ = recorded
    bag = d / "bag"
    assert (bag / "metadata.yaml").exists()
    mcaps = list(bag.glob("*.mcap"))
    assert len(mcaps) == 1
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    counts = Counter()
    with open(mcaps[0], "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for _schema, channel, _message, decoded in reader.iter_decoded_messages():
            counts[channel.topic] += 1
            if channel.topic == "/camera/measurement":
                assert decoded.name == ["stage0"] and len(decoded.position) == 1
    for topic, n in _expected_counts(p).items():
        assert counts[topic] == n, (topic, counts[topic], n)
    assert "/camera/image_raw" not in counts  # frames only with record_images: true


def test_bag_with_rosbags_anyreader_and_qos(recorded):
    d, p, _ = recorded
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore
    from mems_ilc_ros import wire
    counts = Counter()
    samples, exposed = 0, {}
    with AnyReader([d / "bag"], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        qos = {c.topic: c.ext.offered_qos_profiles for c in reader.connections}
        for conn, _t, raw in reader.messages():
            counts[conn.topic] += 1
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.topic == "/stage/ground_truth":
                samples += msg.layout.dim[2].size
            if conn.topic == "/sim/exposure":  # every frame once, in order, in the tick's message
                meta, x = wire.parse_series(bytes(raw))
                first, n = int(meta["frame"]), wire.exposure_frames(meta, x)
                exposed.setdefault(int(meta["trial"]), []).extend(range(first, first + n))
    for topic, n in _expected_counts(p).items():
        assert counts[topic] == n, (topic, counts[topic], n)
    rates = Rates.from_params(p["ilc_node"])
    assert samples == p["ilc_node"]["trials"] * len(rates.truth_steps)
    assert exposed == {t: list(range(len(rates.frame_steps))) for t in range(1, p["ilc_node"]["trials"] + 1)}
    assert qos["/ilc/feedforward"][0].durability.name == "TRANSIENT_LOCAL"
    assert qos["/stage/ground_truth"][0].reliability.name == "RELIABLE"


def test_summary_recomputed_from_the_bag_equals_summary_json(recorded):
    d, _, summary = recorded
    again = report(str(d))
    assert len(again["trials"]) == len(summary["trials"])
    for a, b in zip(summary["trials"], again["trials"]):
        for k in ("rms_10hz_um", "rms_100hz_um", "max_abs_100hz_um", "rms_estimator_um", "beta"):
            assert abs(a[k] - b[k]) <= 1e-9, (k, a[k], b[k])
    figs = set(os.listdir(d / "report"))
    assert {"tracking.png", "error.png", "rms_per_trial.png", "estimate.png", "beta.png", "table.md"} <= figs
    for f in figs:
        if f.endswith(".png"):
            assert (d / "report" / f).stat().st_size > 10000  # a drawn figure, not an empty canvas


def test_recording_images_on_request(tmp_path):
    p = small_params(trials=1)
    p["trial_recorder"]["record_images"] = True
    run_graph(p, run_dir=str(tmp_path), record=True)
    run = read_bag(str(tmp_path / "bag"))
    assert run.counts["/camera/image_raw"] == len(Rates.from_params(p["ilc_node"]).frame_steps)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_run_killed_mid_experiment_leaves_an_open_bag(tmp_path, experiments_dir, sig):
    cfg = tmp_path / "long.yaml"
    text = open(os.path.join(experiments_dir, "paper_d_sine4hz_kf_beta.yaml")).read()
    cfg.write_text(text.replace("trials: 15", "trials: 400"))
    out = tmp_path / "run"
    exe = os.path.join(os.path.dirname(sys.executable), "mems-ilc")
    proc = subprocess.Popen([exe, "run", str(cfg), "--out", str(out)], stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True)
    seen = 0
    end = time.monotonic() + 120
    while seen < 3 and time.monotonic() < end:
        line = proc.stdout.readline()
        if line.startswith("trial "):
            seen += 1
    assert seen == 3
    proc.send_signal(sig)
    assert proc.wait(timeout=60) == 130
    run = read_bag(str(out / "bag"))
    done = summary_from_bag(run)["trials"]
    assert 3 <= len(done) < 400
    assert [t["trial"] for t in done] == list(range(1, len(done) + 1))  # every completed trial, in order
    partial = json.loads((out / "summary.json").read_text())
    assert partial["interrupted"] is True
    assert [t["trial"] for t in partial["trials"]] == [t["trial"] for t in done]  # the bag holds all of them
    for a, b in zip(partial["trials"], done):
        assert abs(a["rms_100hz_um"] - b["rms_100hz_um"]) <= 1e-9


def test_the_interlock_counts_in_the_summary_equal_the_bags(recorded):
    """summary.json's interlock_clipped per trial is what the stage reported in the bag for that trial
    (stage/trial_done `clipped`), attempt by attempt."""
    d, _, summary = recorded
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore
    done = {}
    with AnyReader([d / "bag"], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        conns = [c for c in reader.connections if c.topic == "/stage/trial_done"]
        for conn, _t, raw in reader.messages(connections=conns):
            v = {kv.key: kv.value for kv in reader.deserialize(raw, conn.msgtype).values}
            done[(int(v["trial"]), int(v["attempt"]))] = int(v["clipped"])
    assert summary["trials"]
    for t in summary["trials"]:
        assert t["interlock_clipped"] == done[(t["trial"], t["attempts"])]


def test_the_recorders_libyaml_writes_the_same_bag_as_ruamel(tmp_path):
    """JazzyWriter with rosbags' YAML on libyaml (bag_yaml) against rosbags' own ruamel.yaml: the same files,
    byte for byte, with every topic's QoS; and the same metadata read back."""
    from rosbags.rosbag2 import Reader, StoragePlugin
    from rosbags.typesys import Stores, get_typestore
    from mems_ilc_ros import wire
    from mems_ilc_ros.bag_yaml import libyaml_in_rosbags
    from mems_ilc_ros.trial_recorder import JazzyWriter, bag_qos

    store = get_typestore(Stores.ROS2_JAZZY)
    files = {}
    for fast in (True, False):
        root = tmp_path / str(fast)
        root.mkdir()
        w = JazzyWriter(root / "bag", version=9, storage_plugin=StoragePlugin.MCAP)
        w.fast_yaml = fast
        w.open()
        for i, (name, topic) in enumerate(sorted(wire.TOPICS.items())):
            msgtype = topic.type.__module__.split(".")[0] + "/msg/" + topic.type.__name__
            conn = w.add_connection("/" + name, msgtype, typestore=store,
                                    offered_qos_profiles=[bag_qos(topic.qos)] * (1 + i % 2))
            w.write(conn, 1_000_000_000 + i, bytes([i]) * 16)
        w.close()
        files[fast] = {p.name: p.read_bytes() for p in (root / "bag").iterdir()}
    assert files[True].keys() == files[False].keys() and len(files[True]) == 2
    for name in files[True]:
        assert files[True][name] == files[False][name], name
    metas = []
    for ctx in (libyaml_in_rosbags, __import__("contextlib").nullcontext):
        with ctx(), Reader(tmp_path / "True" / "bag") as r:
            metas.append([(c.topic, c.msgtype, c.digest, c.ext.offered_qos_profiles) for c in r.connections])
    assert metas[0] == metas[1] and len(metas[0]) == len(wire.TOPICS)


def test_rosbags_gets_its_own_yaml_back_after_nested_and_overlapping_blocks():
    import threading
    import rosbags.rosbag2.writer as writer_mod
    from mems_ilc_ros.bag_yaml import LibYAML, libyaml_in_rosbags
    ruamel = writer_mod.YAML
    inside, leave = threading.Event(), threading.Event()

    def other_thread():
        with libyaml_in_rosbags():
            inside.set()
            leave.wait(5)
    t = threading.Thread(target=other_thread)
    t.start()
    inside.wait(5)
    with pytest.raises(KeyError), libyaml_in_rosbags(), libyaml_in_rosbags():
        assert writer_mod.YAML is LibYAML
        raise KeyError
    assert writer_mod.YAML is LibYAML   # the other thread's block still runs
    leave.set()
    t.join(5)
    assert writer_mod.YAML is ruamel
