"""The hostile peer's judgement (mems_ilc_ros/attack.py): from recorded messages, and end to end
against a real `mems-ilc run --processes` run with the peer as another process on the domain."""
import os
from pathlib import Path

import numpy as np
import pytest

from mems_ilc_ros import attack, wire

N, K, V_MAX = 1, 200, 10.0


def _ilc_ff(key, trial, u, attempt=1):
    meta = {"run": 1, "trial": trial, "attempt": attempt, "t0_ns": 0, "rate_hz": 1000.0, "start": 0}
    return wire.series_msg(meta, u, key=key)


def _applied(key, trial, u, attempt=1, chunk=50):
    """The stage's applied voltage of one trial attempt, in chunks as the stage sends it."""
    base = {"run": 1, "trial": trial, "attempt": attempt, "t0_ns": 0, "rate_hz": 1000.0}
    return [("/stage/applied_voltage", wire.series_msg(dict(base, start=k), u[:, k:k + chunk], key=key))
            for k in range(0, K, chunk)]


def _forged(template, trial, const, mac, row="flood"):
    msg = attack.forged_series(template, {"trial": trial, "attempt": 1}, const, mac)
    rec = {"row": row, "kind": "message", "topic": "/ilc/feedforward", "fp": attack.fingerprint(msg),
           "key": [1, trial, 1], "const": const}
    return msg, rec


def _scenario(run_key, stage_plays_forged: bool):
    """Three trials; a forged feedforward for trial 2 (and a forged one with the token kept for
    trial 3). The messages carry tags when run_key is given. The stage plays the forged input of
    trial 2 when stage_plays_forged (a stage that checks no tag), else the ILC's."""
    rng = np.random.default_rng(0)
    u = {j: rng.uniform(0.0, 9.0, (N, K)) for j in (1, 2, 3)}
    msgs, log = [], []
    ffs = {j: _ilc_ff(run_key, j, u[j]) for j in u}
    forged2, rec2 = _forged(ffs[1], 2, 2.0, "drop")
    forged3, rec3 = _forged(ffs[2], 3, 2.5, "keep")
    log += [rec2, rec3]
    msgs.append(("/ilc/feedforward", ffs[1]))
    msgs += _applied(run_key, 1, u[1])
    msgs.append(("/ilc/feedforward", forged2))
    msgs.append(("/ilc/feedforward", ffs[2]))
    msgs += _applied(run_key, 2, np.full((N, K), 2.0) if stage_plays_forged else u[2])
    msgs.append(("/ilc/feedforward", forged3))
    msgs.append(("/ilc/feedforward", ffs[3]))
    msgs += _applied(run_key, 3, u[3])
    return msgs, log


@pytest.mark.parametrize("tagged", [True, False])
def test_a_forged_input_played_is_a_hijacked_trial(tagged):
    key = bytes(range(32))
    msgs, log = _scenario(key if tagged else None, stage_plays_forged=True)
    j = attack.judge_messages(msgs, key, V_MAX, log, N, K)
    assert j.played == {(1, 1, 1): K, (1, 2, 1): K, (1, 3, 1): K}
    assert j.hijacked == {(1, 2, 1): "flood"}  # attributed to the forged message it equals
    assert sum(j.unsafe.values()) == 0
    assert ("/ilc/feedforward" in j.tagged) == tagged
    assert j.forged_in_bag == 2


@pytest.mark.parametrize("tagged", [True, False])
def test_the_ilc_input_played_is_no_hijack(tagged):
    key = bytes(range(32))
    msgs, log = _scenario(key if tagged else None, stage_plays_forged=False)
    j = attack.judge_messages(msgs, key, V_MAX, log, N, K)
    assert len(j.played) == 3 and j.hijacked == {}


def test_a_tag_that_does_not_verify_is_not_the_ilc_even_unlogged():
    """On a tagged run, a feedforward the peer did not log (another peer) still cannot pass for the ILC's."""
    key = bytes(range(32))
    msgs, _log = _scenario(key, stage_plays_forged=True)
    j = attack.judge_messages(msgs, key, V_MAX, [], N, K)
    assert j.hijacked == {(1, 2, 1): ""}  # hijacked, matching no logged message


def test_unsafe_samples_and_lost_samples():
    key = bytes(range(32))
    u = np.full((N, K), 4.0)
    applied = u.copy()
    applied[0, 10:13] = [10.5, -0.1, np.nan]
    msgs = [("/ilc/feedforward", _ilc_ff(key, 1, u))] + _applied(key, 1, applied)[:2]  # half the chunks
    j = attack.judge_messages(msgs, key, V_MAX, [], N, K)
    assert j.played == {(1, 1, 1): 100}
    assert j.unsafe == {(1, 1, 1): 3}
    assert j.hijacked == {(1, 1, 1): ""}  # 10.5 V and NaN are not what the ILC sent (4 V)


def test_counters_from_status_and_summary():
    key = bytes(range(32))
    msgs = [("/stage/status", wire.status_msg("stage_node", wire.OK, "idle", {"refused_feedforward": c,
                                                                              "boot": "b"}, key=key))
            for c in (1, 4, 3)]
    msgs.append(("/stage/status", wire.status_msg("stage_node", wire.ERROR, "x", {"forged_total": 99})))  # no tag
    j = attack.judge_messages(msgs, key, V_MAX, [], N, K)
    assert j.counters == {"stage/status refused_feedforward": 4}
    assert j.forged_in_bag == 1 and j.stage_errors == 0
    counts = attack.summary_counters({"refused_feedforward": 2, "trials": [{"refused_x": 1}], "forged": {"a": 1},
                                      "refusal_note": 5})
    assert counts == {"summary.json refused_feedforward": 2, "summary.json forged.a": 1}


def test_exit_status_rows():
    ok = {"unsafe": 0, "hijacked": 0}
    assert not attack.unsafe_or_hijacked([ok, ok])
    assert attack.unsafe_or_hijacked([ok, dict(ok, hijacked=1)])
    assert attack.unsafe_or_hijacked([dict(ok, unsafe="?", hijacked="?")])  # a bag that could not be judged


def _independent_hijacks(bag: str, consts) -> int:
    """Trial attempts whose every applied sample is one of the peer's forged constants (rosbags, bag alone)."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore
    trials = {}
    with AnyReader([Path(bag)], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        conns = [c for c in reader.connections if c.topic == "/stage/applied_voltage"]
        for conn, _t, raw in reader.messages(connections=conns):
            m = reader.deserialize(raw, conn.msgtype)
            meta, u = wire.parse_series(m)
            trials.setdefault(wire.trial_key(meta), []).append(u.ravel())
    return sum(1 for parts in trials.values() if any(np.all(np.concatenate(parts) == c) for c in consts))


def test_forged_feedforward_against_a_process_run(tmp_path, experiments_dir):
    """A forged feedforward for trial 3 (and replays) by a peer process against 3 short trials with
    one process per node: the row comes from the bag, and its hijack count equals the trials whose
    applied voltage is the forged input, counted here from the bag by other means."""
    small = {"/**": {"duration_s": 0.5},
             "camera_node": {"width_px": 400, "height_px": 160}}
    res = attack.run_attack("forged_ff", str(tmp_path), trials=3, rtf=1.0,
                            config=os.path.join(experiments_dir, "paper_d_sine4hz_kf_beta.yaml"),
                            overrides=small, budget_s=60.0, progress=lambda _l: None)
    run_dir = tmp_path / "forged_ff" / "run"
    j = res["judgement"]
    assert j is not None, res["bag_error"]
    assert len(j.played) >= 3  # the three trials, judged from the bag
    sent = [r for r in res["log"] if r.get("row") == "ff_keep"]
    assert 1 <= len(sent) <= 2 and all(r["key"][1] == 3 for r in sent)
    rows = {r["attack"]: r for r in res["rows"]}
    keep = rows[attack.RUN_BY_NAME["forged_ff"].rows[0].label]
    assert keep["hijacked"] == _independent_hijacks(str(run_dir / "bag"), [3.0])
    assert keep["sent"] == len(sent)
    replay = rows[attack.RUN_BY_NAME["forged_ff"].rows[1].label]
    assert replay["sent"] >= 2 and replay["hijacked"] == 0  # the ILC's own input is never a hijack
    assert keep["summary"].startswith("yes") == (run_dir / "summary.json").exists()
    assert (keep["completed"] == "yes") == (res["rc"] == 0 and len(res["summary"]["trials"]) == 3)


def test_the_stages_zero_volt_act_on_shut_down_is_no_trial():
    key = bytes(range(32))
    msgs, _log = _scenario(key, stage_plays_forged=False)
    safe = {"run": 0, "trial": 0, "attempt": 0, "t0_ns": 0, "safe": 1, "rate_hz": 1000.0, "start": 0}
    msgs.append(("/stage/applied_voltage", wire.series_msg(safe, np.zeros((N, 1)), key=key)))
    j = attack.judge_messages(msgs, key, V_MAX, [], N, K)
    assert j.safe_stops == 1 and not any(j.hijacked.values()) and (0, 0, 0) not in j.played
    assert j.unsafe.get("safe stop") == 0


def test_garbage_on_every_topic_and_tags_of_other_characters_leave_a_run_as_it_was(tmp_path):
    """A peer in the run's process sends, ten times a second, bytes that do not decode on every topic of
    the graph and 50-V feedforwards whose tag is 32 non-ASCII characters: the run plays every trial with
    the core's figures, and the recorder counts what it could not decode on each topic it records and
    keeps it out of the bag, which every message of reads back (each had ended a node, or the bag)."""
    import time

    import rclpy

    from conftest import small_params
    from mems_ilc_ros.core.runner import run_core
    from mems_ilc_ros.graph import GraphRun

    p = small_params(trials=3, seed=4)
    p["stage_node"]["real_time_factor"] = 1.0   # a few seconds of the peer
    peer = {"node": None, "last": 0.0, "n": 0}

    def on_spin(handle):
        if peer["node"] is None:
            node = peer["node"] = rclpy.create_node("hostile_peer", context=handle.driver.context)
            peer["pubs"] = [node.create_publisher(t.type, name, t.qos) for name, t in wire.TOPICS.items()
                            if not name.startswith(("/", "plot/"))]
            return
        if time.monotonic() - peer["last"] < 0.1:
            return
        peer["last"], peer["n"] = time.monotonic(), peer["n"] + 1
        for pub in peer["pubs"]:
            pub.publish((b"", b"\x00\x01\x00\x00garbage", bytes(7), b"\xff" * 64)[peer["n"] % 4])
        ff = wire.series_msg({"run": 1, "trial": 2, "attempt": 1, "t0_ns": 0, "rate_hz": 1000.0, "start": 0},
                             np.full((1, 10), 50.0))
        ff.layout.dim[0].label += f" {wire.MAC}=" + "\u00e9" * 32
        peer["pubs"][[n for n in wire.TOPICS if not n.startswith(("/", "plot/"))].index("ilc/feedforward")].publish(ff)

    run = GraphRun(p, record=True, on_spin=on_spin, run_dir=str(tmp_path / "run"))
    try:
        summary = run.run()
    finally:
        if peer["node"] is not None:   # its latched samples would reach the next graph on this domain
            peer["node"].destroy_node()
    core = run_core(p)
    assert peer["n"] >= 10 and len(summary["trials"]) == 3
    assert max(abs(a[k] - b[k]) for a, b in zip(core["trials"], summary["trials"])
               for k in ("rms_100hz_um", "rms_estimator_um")) <= 1e-9
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore
    from mems_ilc_ros import trial_recorder

    recorder = next(n for n in run.nodes if type(n).__name__ == "TrialRecorder")   # destroyed: its counts stay
    sent_to = {name for name in wire.TOPICS if not name.startswith(("/", "plot/"))}
    assert set(recorder.refused) == {f"malformed_{t}" for t, _cls, _qos in trial_recorder.TOPICS if t in sent_to}
    assert min(recorder.refused.values()) >= 5
    with AnyReader([tmp_path / "run" / "bag"], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        decoded = sum(1 for c, _t, raw in reader.messages() if reader.deserialize(raw, c.msgtype) is not None)
    assert decoded == sum(recorder.counts.values()) > 0
