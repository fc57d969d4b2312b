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


# ---------------------------------------------------------------- the voltage ceiling
def test_v_max_is_bounded_by_the_monotonic_range_of_the_static_map(tmp_path):
    import numpy as np

    from mems_ilc_ros.core import plant
    from mems_ilc_ros.core.params import V_MAX_LIMIT_V
    limit = plant.monotonic_limit_v()
    assert limit == V_MAX_LIMIT_V and 16.0 < limit < 17.0
    # h' > 0 from U_MONOTONIC up to the limit, < 0 just past it
    u = np.linspace(plant.U_MONOTONIC + 0.01, limit - 1e-3, 2000)
    assert plant.static_slope(u).min() > 0 and plant.static_slope(limit + 1e-3) < 0
    assert abs(plant.static_slope(limit)) < 1e-6
    shared = "/**:\n  ros__parameters:\n    v_max_v: {}\n"
    with pytest.raises(ParamError, match=r"v_max_v must be <= 16\.54.*got 20\.0: .*h\(u\) = g\(u\) u.*h'\(u\) < 0"):
        load_experiment(_write(tmp_path, shared.format(20.0)))
    with pytest.raises(ParamError, match="v_max_v must be <= "):
        load_experiment(_write(tmp_path, shared.format(60.0)))  # the old schema's maximum
    assert load_experiment(_write(tmp_path, shared.format(16.5)))["stage_node"]["v_max_v"] == 16.5


# ---------------------------------------------------------------- experiment names
@pytest.mark.parametrize("name", ["my exp", "9lives", "d-sine", "exp/1", "ü_exp", "_x"])
def test_experiment_names_must_suit_bags_and_topics(tmp_path, name):
    f = _write(tmp_path, f"/**:\n  ros__parameters:\n    experiment: '{name}'\n")
    with pytest.raises(ParamError, match="experiment must start with a letter and hold only letters, digits and _") \
            as err:
        load_experiment(f)
    assert "\n" not in str(err.value) and repr(name) in str(err.value)


def test_good_experiment_names_load(tmp_path):
    for name in ("paper_d_sine4hz_kf_beta", "D2", "x"):
        f = _write(tmp_path, f"/**:\n  ros__parameters:\n    experiment: {name}\n")
        assert load_experiment(f)["trial_recorder"]["experiment"] == name


# ---------------------------------------------------------------- namespaces and rclpy's own keys
def test_shipped_files_use_wildcard_node_keys_and_work_in_any_namespace(experiments_dir):
    import yaml
    for name in sorted(os.listdir(experiments_dir)):
        path = os.path.join(experiments_dir, name)
        with open(path) as fh:
            keys = list(yaml.safe_load(fh))
        assert keys[0] == "/**" and all(k == "/**" or k.startswith("/**/") for k in keys), (name, keys)
        assert load_experiment(path, namespace="/lab1") == load_experiment(path)


def test_node_keys_match_like_ros(tmp_path):
    text = ("/**:\n  ros__parameters:\n    seed: 1\n"
            "/**/stage_node:\n  ros__parameters:\n    wear_per_trial: 0.001\n"
            "stage_node:\n  ros__parameters:\n    contact_spread: 0.01\n"
            "/*/stage_node:\n  ros__parameters:\n    trigger_jitter_s: 0.001\n"
            "/lab1/stage_node:\n  ros__parameters:\n    seed: 7\n")
    f = _write(tmp_path, text)
    keys = ("seed", "wear_per_trial", "contact_spread", "trigger_jitter_s")
    root = load_experiment(f)["stage_node"]
    assert tuple(root[k] for k in keys) == (1, 0.001, 0.01, 0.0)
    lab1 = load_experiment(f, namespace="/lab1")["stage_node"]
    assert tuple(lab1[k] for k in keys) == (7, 0.001, 0.0, 0.001)  # later blocks over earlier ones
    deep = load_experiment(f, namespace="/a/b")["stage_node"]
    assert (deep["seed"], deep["wear_per_trial"], deep["trigger_jitter_s"]) == (1, 0.001, 0.0)
    # a block written for one namespace is not silently ignored in another
    g = _write(tmp_path, "/lab2/stage_node:\n  ros__parameters:\n    wear_per_trial: 0.001\n")
    with pytest.raises(ParamError, match=r"no block applies to /stage_node .*'/lab2/stage_node'.*/\*\*/stage_node"):
        load_experiment(g)
    assert load_experiment(g, namespace="lab2")["stage_node"]["wear_per_trial"] == 0.001
    # ... and its values are checked wherever it applies
    h = _write(tmp_path, "/lab2/stage_node:\n  ros__parameters:\n    wear_per_tria: 0.001\n")
    with pytest.raises(ParamError, match="'wear_per_tria'"):
        load_experiment(h, namespace="/lab2")


def test_rclpys_own_parameters_are_accepted(tmp_path):
    f = _write(tmp_path, "/**:\n  ros__parameters:\n    use_sim_time: true\n    start_type_description_service: false\n"
               "/**/stage_node:\n  ros__parameters:\n    qos_overrides:\n      /clock:\n        publisher:\n"
               "          depth: 5\n    wear_per_trial: 0.001\n")
    p = load_experiment(f)
    assert p["stage_node"]["wear_per_trial"] == 0.001 and "use_sim_time" not in p["stage_node"]


# ---------------------------------------------------------------- one parameter source
def test_core_dataclasses_have_no_defaults_of_their_own_and_come_from_the_schema():
    import dataclasses

    from mems_ilc_ros.core.estimator import EstimatorParams
    from mems_ilc_ros.core.model import from_params as model_from_params
    from mems_ilc_ros.core.params import defaults, from_schema
    from mems_ilc_ros.core.plant import TrueStageParams
    from mems_ilc_ros.core.vision import CameraParams
    for cls in (TrueStageParams, EstimatorParams, CameraParams):
        assert all(f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
                   for f in dataclasses.fields(cls)), cls
        assert not hasattr(cls, "validate")
        with pytest.raises(TypeError):
            cls()
        built = from_schema(cls)
        d = defaults(cls.SCHEMA_NODE)
        for f in dataclasses.fields(cls):
            want = model_from_params(d) if f.name == "model" else d[cls.SCHEMA_NAMES.get(f.name, f.name)]
            assert getattr(built, f.name) == want, (cls, f.name)
    tp = from_schema(TrueStageParams)
    assert (tp.gain, tp.shape_slope_per_v) == (0.978, 0.015)  # the schema's, the only ones
    p = defaults("stage_node")
    p["true_gain"] = 0.9
    assert from_schema(TrueStageParams, p, pole_rad_s=95.0).gain == 0.9
    assert from_schema(TrueStageParams, p, pole_rad_s=95.0).pole_rad_s == 95.0
    with pytest.raises(ParamError, match="true_pole_rad_s must be > 0"):
        from_schema(TrueStageParams, pole_rad_s=-1.0)
    with pytest.raises(ParamError, match="no field 'true_gain'"):
        from_schema(TrueStageParams, true_gain=0.9)


def test_every_declared_parameter_is_live_or_read_only_and_the_table_names_only_real_ones():
    from mems_ilc_ros.core.params import LIVE, NODES, read_only, read_only_reason
    for node in NODES:
        names = {p.name for p in node_schema(node)}
        assert LIVE[node] <= names, LIVE[node] - names
        for name in ("v_max_v", "seed", "n_stages", "control_rate_hz", "duration_s", "auth_key_file"):
            assert read_only(node, name)
            assert read_only_reason(node, name).startswith(f"{name} is read-only while the node runs (")
    for node, name in (("camera_node", "width_px"), ("camera_node", "frame_source"), ("camera_node", "image_topic"),
                       ("trial_recorder", "bag_path"), ("ilc_node", "state_file")):
        assert read_only(node, name)
    for node, name in (("stage_node", "real_time_factor"), ("stage_node", "wear_per_trial"),
                       ("ilc_node", "gamma"), ("ilc_node", "experiment"), ("estimator_node", "q_um2")):
        assert not read_only(node, name)
