"""Identification through the node graph into a bag, and refitted from the bag (identify_graph.py)."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from mems_ilc_ros.core import identify as idf
from mems_ilc_ros.core.params import load_experiment
from mems_ilc_ros.identify_graph import GraphIdentify, identify_from_bag, identify_graph, read_identification_bag

DEVICE_B = "config/experiments/device_b_d_sine4hz_kf_beta.yaml"
# 2 ramps of 3 s, 2 offsets x 3 frequencies of 0.5 + 2 s: 8 tests, trials of 3 s
SMALL = idf.Tests(n_ramps=2, offsets_v=(2.0, 6.0), frequencies_hz=(1.1, 7.9, 21.1), ramp_s=3.0, record_s=2.0)
SMALL_ARGS = ["--ramps", "2", "--offsets-v", "2,6", "--frequencies-hz", "1.1,7.9,21.1", "--ramp-s", "3",
              "--record-s", "2"]


def _params():
    return load_experiment(DEVICE_B)


def assert_same_model(a, b, tol=1e-9):
    assert abs(a.model.pole_rad_s - b.model.pole_rad_s) <= tol * a.model.pole_rad_s
    np.testing.assert_allclose(a.model.gain_poly, b.model.gain_poly, rtol=tol, atol=tol)
    assert abs(a.fig4_bound_um - b.fig4_bound_um) <= tol


def test_graph_identify_equals_core_and_the_bag_alone_gives_the_same_model(tmp_path):
    p = _params()
    core = idf.identify(p, SMALL)
    graph, run = identify_graph(p, SMALL, str(tmp_path / "g"))
    assert [r.test.trial for r in run.records] == list(range(1, 9)) and run.chain.trial_s == 3.0
    for rc, rg in zip(idf.schedule(SMALL, 1e-3), run.records):
        assert (rc.kind, rc.offset_v, rc.frequency_hz) == (rg.test.kind, rg.test.offset_v, rg.test.frequency_hz)
    assert_same_model(core, graph)
    t = idf.compare(graph, p)
    assert abs(t["pole_error_pct"]) < 5.0 and t["map_error_pct_of_range"] < 1.0
    refit, info = identify_from_bag(str(tmp_path / "g"))
    assert_same_model(graph, refit, tol=0.0)  # the bag holds the frames the driver fitted, bit for bit
    assert refit.tests == SMALL and refit.chain == run.chain and info == {}
    # the frames the fit read from the bag are those the camera published (a rejected match is NaN)
    _tests, _chain, records = read_identification_bag(str(tmp_path / "g" / "bag"))
    for a, b in zip(records, run.records):
        np.testing.assert_array_equal(a.y_um, b.y_um)
        np.testing.assert_array_equal(a.t_s, b.t_s)


def test_the_cli_refits_a_graph_run_from_its_bag_with_the_true_column_only_for_a_simulated_device(tmp_path):
    from mems_ilc_ros.cli import main
    out = tmp_path / "run"
    assert main(["identify", DEVICE_B, "--backend", "graph", "--out", str(out), *SMALL_ARGS]) == 0
    ran = json.loads((out / "identification.json").read_text())
    assert ran["truth"]["pole_true_rad_s"] == 60.0 and len(ran["sines"]) == 6
    assert json.loads((out / "identify_run.json").read_text())["device"] == "simulated"
    assert main(["identify", "--from-bag", str(out)]) == 0
    refit = json.loads((out / "from_bag" / "identification.json").read_text())
    assert refit["model"] == ran["model"] and refit["truth"] == ran["truth"]
    assert "| pole (rad/s) | 60.00 |" in (out / "from_bag" / "identification.md").read_text()
    # the same bag without its run's files: an unknown device, no true column
    bare = tmp_path / "bare"
    bare.mkdir()
    os.rename(out / "bag", bare / "bag")
    assert main(["identify", "--from-bag", str(bare)]) == 0
    unknown = json.loads((bare / "from_bag" / "identification.json").read_text())
    assert unknown["model"] == ran["model"] and unknown["truth"] == {}
    assert "| pole (rad/s) | - |" in (bare / "from_bag" / "identification.md").read_text()


def test_a_refused_design_plays_nothing_and_says_why_in_one_line(tmp_path, capsys):
    from mems_ilc_ros.cli import main
    out = tmp_path / "refused"
    assert main(["identify", DEVICE_B, "--backend", "graph", "--out", str(out), "--frequencies-hz", "10"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "aliases" in err and not out.exists()
    with pytest.raises(idf.IdentifyError, match="does not fit the stage's trials of duration_s = 2 s"):
        GraphIdentify(_params(), SMALL, str(tmp_path / "a"), attach_key_file=str(tmp_path / "k")).start()
    assert not (tmp_path / "a").exists()


def test_a_lost_stage_keeps_the_tests_done_in_the_bag_and_says_why(tmp_path):
    p = _params()
    p["ilc_node"]["wait_timeout_s"] = 2.0
    run = GraphIdentify(p, SMALL, str(tmp_path / "lost"))

    def lose_the_stage_after_two(_line):
        if len(run.records) == 2:
            run.executor.remove_node(run.nodes[0])  # stage_node: it plays nothing more
    run.progress = lose_the_stage_after_two
    try:
        run.start()
        with pytest.raises(idf.IdentifyError) as err:
            run.play()
    finally:
        problems = run.close()
    assert "test 3: no word from stage_node for 6 s: stage_node lost" in str(err.value)
    assert "\n" not in str(err.value) and problems == []
    tests, _chain, records = read_identification_bag(str(tmp_path / "lost" / "bag"))
    assert tests == SMALL and [r.test.trial for r in records] == [1, 2]
    with pytest.raises(idf.IdentifyError, match="need at least one of each"):
        identify_from_bag(str(tmp_path / "lost"))


def test_identify_attaches_to_a_running_stage_with_its_key_file(tmp_path):
    """A stage started on its own (its process, the experiment's parameters, trials of 3 s) and the run
    key file: identify starts only the camera and the recorder; the table has no true column."""
    from mems_ilc_ros.cli import main
    from mems_ilc_ros.core.auth import create_key_file
    from mems_ilc_ros.graph import write_param_file
    p = _params()
    for values in p.values():
        values["duration_s"] = 3.0
    key = create_key_file(str(tmp_path / "stage.key"))
    p["stage_node"]["auth_key_file"] = key
    config = tmp_path / "device.yaml"
    text = open(DEVICE_B).read().replace("duration_s: 2.0", "duration_s: 3.0")
    config.write_text(text)
    stage_params = write_param_file(p, str(tmp_path / "stage_params.yaml"))
    stage = subprocess.Popen([sys.executable, "-m", "mems_ilc_ros.stage_node", "--ros-args", "--params-file",
                              stage_params], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL)
    try:
        other = tmp_path / "other.yaml"  # a longer exposure than the stage's: the fit's chain would be wrong
        other.write_text(text.replace("/**/stage_node:\n  ros__parameters:\n",
                                      "/**/stage_node:\n  ros__parameters:\n    exposure_s: 0.004\n"))
        assert main(["identify", str(other), "--backend", "graph", "--attach-key-file", key, "--out",
                     str(tmp_path / "other"), *SMALL_ARGS]) == 1
        assert "the running stage_node differs from CONFIG: exposure_s 0.001 (CONFIG: 0.004)" in \
            json.loads((tmp_path / "other" / "identification.json").read_text())["error"]
        out = tmp_path / "attached"
        assert main(["identify", str(config), "--backend", "graph", "--attach-key-file", key, "--out", str(out),
                     *SMALL_ARGS]) == 0
    finally:
        stage.terminate()
        stage.wait(timeout=20)
    got = json.loads((out / "identification.json").read_text())
    assert got["truth"] == {} and json.loads((out / "identify_run.json").read_text())["device"] == "attached"
    core = idf.identify(load_experiment(str(config)), SMALL)  # the core plays trials of the longest test, 3 s
    assert got["model"]["model_pole_rad_s"] == pytest.approx(core.model.pole_rad_s, rel=1e-9)
    np.testing.assert_allclose(got["model"]["model_gain_poly_um_per_v"], core.model.gain_poly, rtol=1e-9, atol=1e-9)


def test_no_stage_to_attach_to_is_one_line_and_the_run_dir_says_so(tmp_path, capsys, monkeypatch):
    from mems_ilc_ros.cli import main
    from mems_ilc_ros.core.auth import create_key_file
    monkeypatch.setattr(GraphIdentify, "STARTUP_TIMEOUT_S", 2.0)
    key = create_key_file(str(tmp_path / "k.key"))
    config = tmp_path / "device.yaml"
    config.write_text(open(DEVICE_B).read().replace("duration_s: 2.0", "duration_s: 3.0"))
    out = tmp_path / "none"
    assert main(["identify", str(config), "--backend", "graph", "--attach-key-file", key, "--out", str(out),
                 *SMALL_ARGS]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "stopped after 0 tests: graph not connected after 2 s" in err[0]
    assert "stage/trial_done has 0 of 1 publishers (stage_node)" in err[0]
    got = json.loads((out / "identification.json").read_text())
    assert got["tests_done"] == [] and got["error"].startswith("graph not connected")
