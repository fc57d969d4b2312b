"""Many cameras (mems_ilc_ros/cameras.py): an array split into camera groups gives every device's figures
of the one-camera run (noise off)."""
import os

import pytest

from mems_ilc_ros import cameras
from mems_ilc_ros.arrays import noise_off, with_shared
from mems_ilc_ros.core.params import load_experiment
from mems_ilc_ros.core.runner import run_core


def _array(experiments_dir, n, trials=2):
    p = load_experiment(os.path.join(experiments_dir, "array_d_4stages_beta.yaml"), {"seed": 3})
    p = noise_off(with_shared(p, n_stages=n))
    p["ilc_node"]["trials"] = trials
    return p


def test_groups_are_consecutive_device_ranges_each_with_a_frame_that_holds_them(experiments_dir):
    groups = cameras.split(_array(experiments_dir, 256), 4)
    assert [(g["camera_node"]["first_stage_index"], g["camera_node"]["n_stages"]) for g in groups] == \
        [(0, 64), (64, 64), (128, 64), (192, 64)]
    assert all(g[node]["n_stages"] == 64 for g in groups for node in g)
    assert (groups[0]["camera_node"]["width_px"], groups[0]["camera_node"]["height_px"]) == (1280, 1024)
    one = cameras.one_camera(_array(experiments_dir, 256))["camera_node"]
    assert (one["width_px"], one["height_px"]) == (2560, 2048)  # 256 tips do not fit 1280x1024
    with pytest.raises(ValueError, match="do not split into 3 equal camera groups"):
        cameras.split(_array(experiments_dir, 256), 3)


def test_split_groups_give_each_devices_figures_of_the_one_camera_run(experiments_dir):
    p = _array(experiments_dir, 8)
    one = run_core(cameras.one_camera(p))
    merged = cameras.merge([run_core(g) for g in cameras.split(p, 4)])
    assert len(merged["trials"][0]["stages"]) == 8
    assert cameras.max_device_difference(one, merged) <= 1e-6
    # the comparison can fail: the devices in another order do not match
    swapped = {"trials": [dict(t, stages=t["stages"][2:] + t["stages"][:2]) for t in merged["trials"]]}
    assert cameras.max_device_difference(one, swapped) > 1e-3


def test_with_noise_on_each_device_on_its_groups_camera_agrees_with_one_camera_within_the_noise(experiments_dir):
    """The table of `make scale` (arrays.agreement_table's style): per device, the largest difference
    over seeds between the groups and the one camera stays below the seed-to-seed spread."""
    from mems_ilc_ros.arrays import agreement_table
    p = load_experiment(os.path.join(experiments_dir, "array_d_4stages_beta.yaml"))
    p["ilc_node"]["trials"] = 3
    cmp = cameras.compare(p, 2, seeds=(0, 1, 2))
    assert cmp["n"] == 4 and len(cmp["array"]) == 3 and len(cmp["single"][0]) == 4
    text, ok = agreement_table(cmp, "rms_100hz_um", ("on its group's camera", "all on one camera"))
    assert ok and text.count("| yes |") == 4 and "all on one camera: mean" in text
    # with the noise on the two runs differ (other frames around the tips): the agreement is not equality
    diff = [max(abs(a[i]["rms_100hz_um"] - s[i]["rms_100hz_um"]) for a, s in zip(cmp["array"], cmp["single"]))
            for i in range(4)]
    assert max(diff) > 1e-6
