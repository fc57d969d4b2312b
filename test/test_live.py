"""The live view (`mems-ilc run --live`): a plain websockets client speaking the Foxglove protocol
subscribes to every channel while a run plays, receives each channel's messages and decodes them
against the schemas the server advertised; the run's figures are those of a run without it. The
network part runs in a network namespace of its own (unshare -rn, loopback only)."""
import asyncio
import base64
import json
import os
import struct
import subprocess
import sys
import threading
import time

import pytest

from conftest import small_params
from mems_ilc_ros import live
from mems_ilc_ros.core.rates import Rates, tick_steps

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)
PORT = 8765  # inside the test's own network namespace
TRIALS = 2


def validate(value, schema, where="$"):
    """value against a JSON Schema (the subset the live view's schemas use); AssertionError names where."""
    types = schema.get("type")
    if types is not None:
        names = types if isinstance(types, list) else [types]
        ok = {"object": lambda v: isinstance(v, dict), "array": lambda v: isinstance(v, list),
              "string": lambda v: isinstance(v, str), "null": lambda v: v is None,
              "integer": lambda v: isinstance(v, int) and not isinstance(v, bool),
              "number": lambda v: isinstance(v, (int, float)) and not isinstance(v, bool)}
        assert any(ok[t](value) for t in names), f"{where}: {type(value).__name__} is not {types}"
    if isinstance(value, dict):
        for key in schema.get("required", []):
            assert key in value, f"{where}: no {key!r}"
        for key, sub in schema.get("properties", {}).items():
            if key in value:
                validate(value[key], sub, f"{where}.{key}")
    if isinstance(value, list) and "items" in schema:
        for i, item in enumerate(value):
            validate(item, schema["items"], f"{where}[{i}]")


def _client(result, stop):
    """Connect (retrying until the server is up), subscribe to every advertised channel, collect."""
    import websockets

    async def run():
        while True:
            try:
                ws = await websockets.connect(f"ws://127.0.0.1:{PORT}", max_size=None,
                                              subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"])
                break
            except OSError:
                if stop.is_set():
                    return
                await asyncio.sleep(0.02)
        result["subprotocol"] = ws.subprotocol
        subs = {}
        try:
            while not stop.is_set():
                try:
                    frame = await asyncio.wait_for(ws.recv(), 0.1)
                except asyncio.TimeoutError:
                    continue
                if isinstance(frame, str):
                    msg = json.loads(frame)
                    result["ops"].append(msg["op"])
                    if msg["op"] == "advertise":
                        new = []
                        for ch in msg["channels"]:
                            sid = len(subs) + 1
                            subs[sid] = ch
                            result["channels"][ch["topic"]] = dict(ch, messages=[])
                            new.append({"id": sid, "channelId": ch["id"]})
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                else:  # opcode 1 (message data), subscription id, log time, payload
                    opcode, sid, log_time = struct.unpack_from("<BIQ", frame)
                    assert opcode == 1
                    result["channels"][subs[sid]["topic"]]["messages"].append((log_time, frame[13:].decode()))
        except websockets.ConnectionClosed:
            pass
        finally:
            await ws.close()

    asyncio.run(run())


def _inside(out_path, run_dir):
    """Run in the namespace: a run with the live view and a client, then the same run without it."""
    from mems_ilc_ros.graph import run_graph
    p = small_params(trials=TRIALS, seed=3)
    result = {"channels": {}, "ops": []}
    stop = threading.Event()
    client = threading.Thread(target=_client, args=(result, stop))
    client.start()
    try:
        result["live"] = run_graph(p, run_dir=os.path.join(run_dir, "live"), record=False, live_port=PORT)
        time.sleep(0.3)  # the last messages on the wire
    finally:
        stop.set()
        client.join()
    result["plain"] = run_graph(p, run_dir=os.path.join(run_dir, "plain"), record=False)
    with open(out_path, "w") as fh:
        json.dump(result, fh)


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    d = tmp_path_factory.mktemp("live")
    out = d / "result.json"
    code = (f"import sys; sys.path.insert(0, {HERE!r}); import test_live; "
            f"test_live._inside({str(out)!r}, {str(d)!r})")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([REPO, HERE, os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.run(["unshare", "-rn", "sh", "-c", 'ip link set lo up && exec "$0" -c "$1"',
                           sys.executable, code], env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(out.read_text()), small_params(trials=TRIALS, seed=3)


def test_a_foxglove_client_gets_every_channel_and_decodes_it_against_its_schema(served):
    result, p = served
    assert result["subprotocol"] in ("foxglove.sdk.v1", "foxglove.websocket.v1")
    assert result["ops"][0] == "serverInfo" and "advertise" in result["ops"]
    channels = result["channels"]
    assert set(channels) == set(live.CHANNELS)
    decoded = {}
    for topic, ch in channels.items():
        assert ch["encoding"] == "json" and ch["schemaEncoding"] == "jsonschema"
        assert ch["schemaName"] == live.CHANNELS[topic][0]
        schema = json.loads(ch["schema"])
        assert ch["messages"], f"nothing received on {topic}"
        decoded[topic] = []
        for _t, text in ch["messages"]:
            msg = json.loads(text)
            validate(msg, schema, topic)
            decoded[topic].append(msg)
    rates = Rates.from_params(p["ilc_node"])
    # the live view reads camera/image_raw, so the stage ticks at tick_s (one frame a tick)
    ticks = -(-rates.steps // tick_steps(dict(p["stage_node"], control_rate_hz=p["ilc_node"]["control_rate_hz"]),
                                         rates, images_read=lambda: True))
    n_frames = len(rates.frame_steps)
    assert len(decoded["/live/reference"]) == len(decoded["/live/estimate"]) == TRIALS
    assert len(decoded["/live/output"]) == len(decoded["/live/error_100hz"]) == TRIALS * ticks
    assert len(decoded["/live/error_10hz"]) == TRIALS * n_frames
    # the last message of a trial holds all of it: every truth sample, every frame
    by_trial = {m["trial"]: m for m in decoded["/live/output"]}
    assert sorted(by_trial) == list(range(1, TRIALS + 1))
    assert all(len(m["t_s"]) == len(rates.truth_steps) == len(m["stages"][0]["value_um"]) for m in by_trial.values())
    assert all(len(m["t_s"]) == rates.steps + 1 for m in decoded["/live/estimate"])
    assert max(len(m["t_s"]) for m in decoded["/live/error_10hz"]) == n_frames
    # RMS and beta per trial: what the run reported
    figures = ("rms_10hz_um", "rms_100hz_um", "max_abs_100hz_um", "rms_estimator_um", "beta")
    metrics = decoded["/live/metrics"]
    assert [m["trial"] for m in metrics] == [t["trial"] for t in result["live"]["trials"]]
    for m, t in zip(metrics, result["live"]["trials"]):
        assert all(m[f] == t[f] for f in figures), (m, t)
    # the frame and its matched tips
    img = decoded["/live/camera/image"][-1]
    data = base64.b64decode(img["data"])
    assert img["encoding"] == "mono8" and len(data) == img["step"] * img["height"]
    assert (img["width"], img["height"]) == (p["camera_node"]["width_px"], p["camera_node"]["height_px"])
    ann = decoded["/live/camera/annotations"][-1]
    assert len(ann["circles"]) == p["ilc_node"]["n_stages"] and ann["circles"][0]["timestamp"] == img["timestamp"]
    x, y = ann["circles"][0]["position"]["x"], ann["circles"][0]["position"]["y"]
    row = data[int(round(y)) * img["step"]:(int(round(y)) + 1) * img["step"]]
    # the paddle is bright up to the tip: brighter just behind the mark than just ahead of it
    behind = sum(row[int(x) - 12:int(x) - 8]) / 4
    ahead = sum(row[int(x) + 8:int(x) + 12]) / 4
    assert behind > ahead + 40, (behind, ahead)


def test_a_run_with_the_live_view_gives_the_same_figures(served):
    from test_graph import assert_same
    result, _p = served
    assert_same(result["plain"], result["live"], tol=0.0)


def test_the_layout_names_the_live_channels():
    text = open(os.path.join(REPO, "config", "foxglove", "mems_ilc.json")).read()
    layout = json.loads(text)
    found = set()

    def walk(v):
        if isinstance(v, dict):
            for k, sub in v.items():
                walk(k)
                walk(sub)
        elif isinstance(v, list):
            for sub in v:
                walk(sub)
        elif isinstance(v, str) and v.startswith("/live/"):
            found.add(v.split(".")[0])
    walk(layout)
    assert found == set(live.CHANNELS)
    assert {"configById", "layout"} <= set(layout)
    panels = set(layout["configById"])

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])
    assert sorted(leaves(layout["layout"])) == sorted(panels)


def test_the_live_view_binds_loopback_only_and_needs_the_graph():
    from mems_ilc_ros.cli import main
    with pytest.raises(ValueError, match="loopback"):
        live.LiveView(None, small_params(), host="0.0.0.0")
    cfg = os.path.join(REPO, "config", "experiments", "paper_d_sine4hz_kf_beta.yaml")
    with pytest.raises(SystemExit) as exc:
        main(["run", cfg, "--out", "/nonexistent", "--backend", "core", "--live"])
    assert exc.value.code == 2
