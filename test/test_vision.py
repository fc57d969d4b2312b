import numpy as np
import pytest

from mems_ilc_ros.core.params import ParamError, from_schema
from mems_ilc_ros.core.rng import stream
from mems_ilc_ros.core.vision import Camera, CameraParams, Matcher, Renderer, VisionError, array_layout


def _camera(n=1, **kw):
    return Camera(from_schema(CameraParams, **kw), n, seed=7)


def test_matcher_is_subpixel_accurate_without_jitter():
    cam = _camera(jitter_um=0.0)
    errs = []
    for f, x in enumerate(np.linspace(0.0, 60.0, 40)):
        _, m = cam.measure(np.full((1, 3), x), 1, f)
        assert m.accepted[0] and m.score[0] > 0.9
        errs.append(m.x_um[0] - x)
    assert np.max(np.abs(errs)) < 0.03  # < 0.1 px at 0.35 um/px


def test_scene_jitter_sets_the_measurement_sigma():
    cam = _camera(jitter_um=0.22)
    errs = [cam.measure(np.full((1, 1), 20.0), 1, f)[1].x_um[0] - 20.0 for f in range(150)]
    assert 0.17 < np.std(errs) < 0.27
    assert abs(np.mean(errs)) < 0.06


def test_motion_blur_measures_the_exposure_average():
    cam = _camera(jitter_um=0.0)
    xs = np.linspace(10.0, 12.0, 9)[None, :]  # 2 um of travel during the exposure
    _, m = cam.measure(xs, 1, 0)
    assert m.x_um[0] == pytest.approx(11.0, abs=0.05)


def test_frame_without_a_pattern_is_rejected():
    cam = _camera()
    p = cam.params
    blank_noise = np.clip(p.background_dn + 4 * stream(1, "t").standard_normal((p.height_px, p.width_px)), 0, 255)
    m = cam.matcher.match(blank_noise.astype(np.uint8))
    assert not m.accepted[0] and np.isnan(m.x_um[0]) and "below threshold" in m.reasons[0]
    flat = np.full((p.height_px, p.width_px), 40, np.uint8)
    m2 = cam.matcher.match(flat)
    assert not m2.accepted[0] and "blank" in m2.reasons[0]


def test_occluded_and_low_contrast_frames_are_rejected():
    cam = _camera()
    img, m = cam.measure(np.full((1, 1), 30.0), 1, 0)
    assert m.accepted[0]
    rx, ry = cam.rest_px[0]
    occluded = img.copy()
    occluded[int(ry) - 40:int(ry) + 40, :] = 40
    occluded[int(ry) - 40:int(ry) + 40, :] += np.uint8(3) * (np.arange(occluded.shape[1]) % 2).astype(np.uint8)
    m2 = cam.matcher.match(occluded)
    assert not m2.accepted[0]
    low = Camera(from_schema(CameraParams, pattern_dn=2.0, read_noise_dn=6.0), 1, seed=7)
    _, m3 = low.measure(np.full((1, 1), 30.0), 1, 0)
    assert not m3.accepted[0]


def test_out_of_range_tip_is_not_turned_into_a_position():
    cam = _camera()
    _, m = cam.measure(np.full((1, 1), 150.0), 1, 0)  # far outside the search range
    assert not m.accepted[0] and np.isnan(m.x_um[0])


def test_several_devices_in_one_frame():
    cam = _camera(n=8, jitter_um=0.0)
    x = np.linspace(5, 60, 8)
    _, m = cam.measure(np.repeat(x[:, None], 2, axis=1), 1, 0)
    assert m.accepted.all()
    np.testing.assert_allclose(m.x_um, x, atol=0.03)


def test_layout_refuses_too_many_devices():
    with pytest.raises(VisionError, match="do not fit"):
        array_layout(500, from_schema(CameraParams))


def test_frames_are_deterministic_per_seed_trial_frame():
    cam = _camera()
    a = cam.frame(np.full((1, 1), 10.0), 2, 3)
    b = cam.frame(np.full((1, 1), 10.0), 2, 3)
    c = cam.frame(np.full((1, 1), 10.0), 2, 4)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert a.dtype == np.uint8 and a.shape == (1024, 1280)


def test_bad_settings_are_clear_errors():
    with pytest.raises(ParamError, match="um_per_px must be > 0"):  # the schema's check, not one of its own
        from_schema(CameraParams, um_per_px=0)
    with pytest.raises(ParamError, match="travel_max_um .* must exceed travel_min_um"):
        from_schema(CameraParams, travel_min_um=10.0, travel_max_um=5.0)
    r = Renderer(from_schema(CameraParams), np.zeros((2, 2)) + 200)
    with pytest.raises(VisionError, match="positions for 2 devices"):
        r.render(np.zeros((3, 1)), noise=False)
    with pytest.raises(VisionError, match="mono"):
        Matcher(from_schema(CameraParams), np.zeros((1, 2)) + 200).match(np.zeros((10, 10, 3), np.uint8))
