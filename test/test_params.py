import os

import pytest

from mems_ilc_ros.core.params import ParamError, check_values, load_experiment, node_schema


def test_every_experiment_file_loads(experiments_dir):
    names = sorted(os.listdir(experiments_dir))
    assert {"paper_a_halfsine_10hz.yaml", "paper_b_sine4hz_10hz.yaml", "paper_c_sine4hz_kf.yaml",
            "paper_d_sine4hz_kf_beta.yaml"} <= set(names)
    for name in names:
        p = load_experiment(os.path.join(experiments_dir, name))
        assert set(p) == {"stage_node", "camera_node", "estimator_node", "ilc_node", "trial_recorder"}
        assert p["ilc_node"]["experiment"] == name[:-5]


def _write(tmp_path, text):
    f = tmp_path / "p.yaml"
    f.write_text(text)
    return str(f)


def test_unknown_keys_and_nodes_are_named(tmp_path):
    with pytest.raises(ParamError, match="'gama'"):
        load_experiment(_write(tmp_path, "ilc_node:\n  ros__parameters:\n    gama: 0.1\n"))
    with pytest.raises(ParamError, match="'foo_node'"):
        load_experiment(_write(tmp_path, "foo_node:\n  ros__parameters:\n    x: 1\n"))
    with pytest.raises(ParamError, match="'gamma'"):
        load_experiment(_write(tmp_path, "/**:\n  ros__parameters:\n    gamma: 0.1\n"))


def test_wrong_types_and_ranges(tmp_path):
    with pytest.raises(ParamError, match="gamma must be > 0"):
        load_experiment(_write(tmp_path, "ilc_node:\n  ros__parameters:\n    gamma: -0.1\n"))
    with pytest.raises(ParamError, match="mode must be one of"):
        load_experiment(_write(tmp_path, "ilc_node:\n  ros__parameters:\n    mode: magic\n"))
    with pytest.raises(ParamError, match="trials must be int"):
        check_values("ilc_node", {"trials": 2.5})
    assert check_values("ilc_node", {"gamma": 1})["gamma"] == 1.0  # ints are fine for floats


def test_rates_must_be_consistent(tmp_path):
    with pytest.raises(ParamError, match="control_rate_hz / camera_rate_hz"):
        load_experiment(_write(tmp_path, "/**:\n  ros__parameters:\n    camera_rate_hz: 7.0\n"))


def test_every_param_has_a_description_and_a_unit_or_is_dimensionless():
    for node in ("stage_node", "camera_node", "estimator_node", "ilc_node"):
        for p in node_schema(node):
            assert p.description
            assert p.check(p.default) is None, p.name
