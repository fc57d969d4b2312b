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


# ---------------------------------------------------------------- rendering, batched
def test_fast_antiderivative_is_bit_identical_and_erf_saturates_where_it_is_skipped():
    from scipy.special import erf

    from mems_ilc_ros.core.vision import _ERF_SATURATED_Z, SQRT2, _psi, _psi_exact
    z = np.concatenate([np.linspace(-120, 120, 400_001), stream(0, "t").standard_normal(10_000) * 9])
    assert np.array_equal(_psi(z), _psi_exact(z))
    far = np.linspace(_ERF_SATURATED_Z, 300, 2_000_001)
    assert np.all(erf(far / SQRT2) == 1.0) and np.all(erf(-far / SQRT2) == -1.0)


@pytest.mark.parametrize("n, samples, integer_rest", [(1, 5, True), (8, 1, True), (64, 5, True), (6, 9, False)])
def test_batched_rendering_equals_drawing_device_by_device(n, samples, integer_rest):
    p = from_schema(CameraParams)
    rng = stream(3, "t", n)
    if integer_rest:
        rest = array_layout(n, p)
    else:  # anywhere, boxes cut by the frame's border included (overlapping layouts take the other path)
        rest = np.array([[1250.3, 30.7], [20.2, 990.1], [300.5, 300.25], [700.9, 500.5], [1000.1, 800.8],
                         [300.5, 700.2]])
    r = Renderer(p, rest)
    for trial in range(3):
        expo = rng.uniform(-8, 78, (n, 1)) + np.linspace(0.0, rng.uniform(0, 3), samples)[None, :]
        for noise in (True, False):
            jitter = rng.standard_normal(2) * p.jitter_um
            boxes = r._boxes(expo, jitter)
            from mems_ilc_ros.core.vision import _overlapping
            assert len(boxes) and not _overlapping(boxes)
            frames = []
            for draw in (r._render_batched, r._render_one_by_one):
                frame = np.zeros((p.height_px, p.width_px), np.uint8)
                draw(frame, expo, jitter, boxes, stream(5, "noise", trial) if noise else None)
                frames.append(frame)
            assert np.array_equal(*frames)
            assert frames[0].max() > 150  # the devices are there


def test_overlapping_devices_are_drawn_together():
    r = Renderer(from_schema(CameraParams, jitter_um=0.0), np.array([[400.0, 500.0], [430.0, 505.0]]))
    frame, _ = r.render(np.zeros((2, 1)), noise=False)
    alone, _ = Renderer(from_schema(CameraParams, jitter_um=0.0), np.array([[400.0, 500.0]])).render(np.zeros((1, 1)), noise=False)
    assert not np.array_equal(frame, alone) and frame[495:515, 380:440].max() > 150


def test_non_finite_exposure_is_a_clear_error():
    r = Renderer(from_schema(CameraParams), array_layout(1, from_schema(CameraParams)))
    with pytest.raises(VisionError, match="finite"):
        r.render(np.array([[np.nan, 1.0]]), noise=False)


# ---------------------------------------------------------------- matching near a prediction
def _frames(cam, n_frames, rng):
    for f in range(n_frames):
        x = rng.uniform(-3.0, 73.0, cam.n_stages)
        yield x, cam.frame(x[:, None] + np.linspace(0.0, 0.4, 5)[None, :], 1, f)


@pytest.mark.parametrize("n", [1, 16, 64])
def test_search_near_the_prediction_equals_the_full_window_within_a_thousandth_of_the_jitter(n):
    cam = _camera(n=n)
    rng = stream(11, "t", n)
    radius = cam.matcher.near_radius_um
    for _, frame in _frames(cam, 6 if n < 64 else 3, rng):
        full = cam.matcher.match(frame)
        assert full.accepted.all() and not full.near.any()
        pred = np.stack([full.x_um + rng.uniform(-0.9, 0.9, n) * radius, full.y_um + rng.uniform(-0.5, 0.5, n)], 1)
        near = cam.matcher.match(frame, pred)
        assert near.near.all() and near.accepted.all()
        assert np.max(np.abs(near.x_um - full.x_um)) <= 1e-3 * cam.params.jitter_um
        assert np.max(np.abs(near.y_um - full.y_um)) <= 1e-3 * cam.params.jitter_um
        np.testing.assert_allclose(near.score, full.score, atol=1e-5)


def test_a_device_that_jumps_is_found_in_the_full_window():
    cam = _camera(n=4)
    x = np.array([10.0, 30.0, 50.0, 70.0])
    frame = cam.frame(np.repeat(x[:, None], 3, axis=1), 1, 0)
    full = cam.matcher.match(frame)
    pred = np.stack([x + [0.5, 30.0, -25.0, -3 * cam.matcher.near_radius_um], np.zeros(4)], 1)  # 3 far off
    got = cam.matcher.match(frame, pred)
    assert got.accepted.all() and list(got.near) == [True, False, False, False]
    assert np.max(np.abs(got.x_um - full.x_um)) <= 1e-3 * cam.params.jitter_um  # found over the whole travel
    np.testing.assert_allclose(got.x_um, x, atol=0.8)
    gone = cam.frame(np.full((4, 3), 150.0), 1, 1)  # far out of range (a neighbour's window sees it)
    a, b = cam.matcher.match(gone, pred), cam.matcher.match(gone)
    assert not a.accepted[0] and np.array_equal(a.accepted, b.accepted) and a.reasons[0] == b.reasons[0]
    assert np.nanmax(np.abs(a.x_um - b.x_um)) <= 1e-3 * cam.params.jitter_um
    # a prediction just off the window's edge: the peak lies on the edge of the small window, not inside
    off = (cam.matcher.near_radius_um + 1.5) * np.array([1, 1, 1, -1])  # (+ at 70 um: the window moves inside)
    edge = cam.matcher.match(frame, np.stack([x + off, np.zeros(4)], 1))
    # (the next two were off alike the first: found near their predictions moved by its shift; the last not)
    assert edge.accepted.all() and edge.near.tolist() == [False, True, True, False]
    assert np.max(np.abs(edge.x_um - full.x_um)) <= 1e-3 * cam.params.jitter_um


def test_devices_that_moved_alike_are_found_near_the_first_ones_shift():
    """All devices off their predictions by the same far move (a learned input changed alike, the scene's
    jitter): the first missed one is looked for over the whole travel, the others near their predictions
    moved as far; one that moved otherwise is still found over the whole travel."""
    cam = _camera(n=16)
    rng = stream(5, "t")
    x = rng.uniform(12.0, 48.0, 16)
    frame = cam.frame(x[:, None] + np.linspace(0.0, 0.3, 4)[None, :], 1, 0)
    full = cam.matcher.match(frame)
    move = 4 * cam.matcher.near_radius_um
    pred = np.stack([full.x_um - move + rng.uniform(-0.5, 0.5, 16), full.y_um + rng.uniform(-0.3, 0.3, 16)], 1)
    got = cam.matcher.match(frame, pred)
    assert got.accepted.all() and list(got.near) == [False] + [True] * 15
    for k in ("x_um", "y_um"):
        assert np.max(np.abs(getattr(got, k) - getattr(full, k))) <= 1e-3 * cam.params.jitter_um
    pred[5, 0] += 2 * move   # this one moved the other way
    pred[0, 0] = full.x_um[0] + 0.5  # and the first is found near its own prediction now
    got = cam.matcher.match(frame, pred)
    assert got.accepted.all() and got.near.tolist() == [True, False] + [True] * 3 + [False] + [True] * 10
    assert np.max(np.abs(got.x_um - full.x_um)) <= 1e-3 * cam.params.jitter_um
    # the first missed one not found at all (out of view): the others as before, each over the whole travel
    gone = cam.frame(np.concatenate([[400.0], x[1:]])[:, None] + np.zeros((1, 4)), 1, 1)
    ref = cam.matcher.match(gone)
    got = cam.matcher.match(gone, np.stack([full.x_um - move, full.y_um], 1))
    assert not got.accepted[0] and got.accepted[1:].all() and not got.near[1:].any()
    assert np.max(np.abs(got.x_um[1:] - ref.x_um[1:])) <= 1e-3 * cam.params.jitter_um


def test_no_prediction_for_a_device_means_the_full_window_and_bad_shapes_are_refused():
    cam = _camera(n=2)
    frame = cam.frame(np.array([[20.0], [40.0]]), 1, 0)
    got = cam.matcher.match(frame, np.array([[np.nan, np.nan], [40.0, 0.0]]))
    assert list(got.near) == [False, True] and got.accepted.all()
    assert cam.matcher.match(frame, np.array([20.0, 40.0])).near.all()  # x alone
    with pytest.raises(VisionError, match="prediction of shape"):
        cam.matcher.match(frame, np.zeros((3, 2)))
    out = cam.matcher.match(np.full(frame.shape, 40, np.uint8), np.array([20.0, 40.0]))
    assert not out.accepted.any() and all("blank" in r for r in out.reasons)


def test_the_camera_predicts_from_the_run_before_and_from_the_last_frame():
    cam, plain = _camera(), _camera()
    plain.predict = False
    x = 25.0 + 9.5 * np.sin(2 * np.pi * 0.4 * np.arange(12))  # 4 Hz seen at 10 Hz: far moves between frames
    near_flags = {}
    for trial, attempt, offset in ((1, 1, 0.0), (1, 2, 0.3), (2, 1, 1.0)):
        for f, xf in enumerate(x):
            expo = np.full((1, 5), xf + offset)
            _, m = cam.measure(expo, trial, f, attempt)
            _, ref = plain.measure(expo, trial, f, attempt)
            assert abs(m.x_um[0] - ref.x_um[0]) <= 1e-3 * cam.params.jitter_um
            assert not ref.near[0]  # predict off: the full window, as before
            near_flags[(trial, attempt, f)] = bool(m.near[0])
    assert not near_flags[(1, 1, 0)]
    # first run: only frames close to the last one were searched near it; later runs: every frame
    assert sum(near_flags[(1, 1, f)] for f in range(12)) < 12
    assert all(near_flags[(1, 2, f)] and near_flags[(2, 1, f)] for f in range(12))


def test_a_lost_or_rejected_frame_leaves_no_prediction_behind():
    cam = _camera(occlusion_rate=0.0)
    for f in range(3):
        cam.measure(np.full((1, 3), 30.0), 1, f)
    cam.measure(np.full((1, 3), 150.0), 1, 3)  # out of view: rejected
    assert np.isfinite(cam.memory.prediction(3)).all()  # the run before has none: the last accepted frame
    _, m = cam.measure(np.full((1, 3), 30.5), 2, 3)  # next run, frame 3: the run before rejected it
    assert not m.near[0] and m.accepted[0]   # and this run has no frame yet: the full window
    _, m2 = cam.measure(np.full((1, 3), 30.5), 2, 4)  # the run before has no frame 4: this run's frame 3
    assert m2.near[0] and m2.accepted[0]
    assert cam.memory.previous[3][0, 0] != cam.memory.previous[3][0, 0]  # NaN kept as "no position"


@pytest.mark.parametrize("width", [1280, 1001])
def test_background_of_some_rows_is_the_whole_frames_there_and_leaves_the_stream_alike(width):
    from mems_ilc_ros.core.vision import _background_rows, _random_bits
    lut = np.arange(256, dtype=np.uint8)[::-1].copy()
    for rows in ([(0, 77)], [(3, 9), (8, 20)], [(5, 6), (6, 7), (40, 50)], [(70, 90), (0, 1)]):
        a, b = stream(1, "t"), stream(1, "t")
        full = lut[_random_bits(a, 77 * width, np.uint8).reshape(77, width)]
        part = _background_rows(b, 77, width, rows, lut)
        inside = np.zeros(77, bool)
        for r0, r1 in rows:
            inside[r0:r1] = True
        assert (part[inside] == full[inside]).all() and not part[~inside].any()
        assert a.standard_normal(3).tolist() == b.standard_normal(3).tolist()  # the stream goes on alike


@pytest.mark.parametrize("n", [1, 5])
def test_a_camera_rendering_only_the_rows_it_matches_in_measures_the_same(n):
    whole, rows = _camera(n, occlusion_rate=0.1, drop_rate=0.1), _camera(n, occlusion_rate=0.1, drop_rate=0.1)
    start = np.random.default_rng(n).uniform(0.0, 60.0, (n, 1))
    seen = {"near": 0, "full": 0, "lost": 0}
    for trial in (1, 2):
        for f in range(25):   # far moves between frames; trial 2 near trial 1's positions
            expo = start + 6.0 * np.sin(f + np.arange(n)[:, None]) + 0.2 * trial + np.linspace(0.0, 0.3, 4)
            if f == 7:
                expo[0] += 400.0   # out of view: rejected
            a, ma = whole.measure(expo, trial, f)
            b, mb = rows.measure(expo, trial, f, full_frame=False)
            if ma is None:
                assert mb is None
                seen["lost"] += 1
                continue
            for k in ("x_um", "y_um", "score", "accepted", "near"):
                assert np.array_equal(getattr(ma, k), getattr(mb, k), equal_nan=k in ("x_um", "y_um"))
            assert ma.reasons == mb.reasons
            seen["near"] += int(ma.near.sum())
            seen["full"] += int((~ma.near).sum())
            for r0, r1 in rows.matcher.rows_read(a.shape):
                assert (a[r0:r1] == b[r0:r1]).all()
            assert b.mean() < a.mean()   # the rest was not rendered
    assert min(seen.values()) > 0   # both ways of matching, and lost frames, were met


def test_a_generator_holding_back_half_a_word_gets_the_whole_frame_and_goes_on_alike():
    """advance() would drop the 32-bit draw PCG64 holds back: the camera then renders the whole background."""
    cam = _camera(1)
    rows = cam.matcher.rows_read((cam.params.height_px, cam.params.width_px))
    a, b = stream(2, "t"), stream(2, "t")
    a.random(dtype=np.float32), b.random(dtype=np.float32)   # one 32-bit half of a word used, the other held
    fa = cam.renderer.render(np.full((1, 3), 20.0), a)[0]
    fb = cam.renderer.render(np.full((1, 3), 20.0), b, rows=rows)[0]
    assert np.array_equal(fa, fb)
    assert a.integers(0, 2 ** 32, 4, dtype=np.uint32).tolist() == b.integers(0, 2 ** 32, 4, dtype=np.uint32).tolist()


@pytest.mark.parametrize("nx, ny, m", [(35, 13, 1), (253, 13, 16), (3, 3, 40), (60, 20, 5)])
def test_the_batched_ncc_is_opencvs_normed_correlation_window_by_window(nx, ny, m):
    """_NearSearch.ncc of many windows at once against cv2.matchTemplate (TM_CCOEFF_NORMED) of each: random,
    flat (a zero denominator: 0) and half-saturated windows."""
    import cv2
    from mems_ilc_ros.core.vision import _NearSearch
    cam = Camera(from_schema(CameraParams), 1, seed=0)
    tpl = cam.matcher.template
    ns = _NearSearch(tpl, nx, ny)
    rng = np.random.default_rng(nx + m)
    win = rng.integers(0, 256, (m, ns.h, ns.w)).astype(np.uint8)
    win[0] = 50                                  # flat
    if m > 2:
        win[1, :, : ns.w // 2] = 255             # half saturated
    got = ns.ncc(win)
    assert got.shape == (m, ny, nx)
    for j in range(m):
        want = cv2.matchTemplate(win[j].astype(np.float32), tpl, cv2.TM_CCOEFF_NORMED)
        want = np.nan_to_num(want, nan=0.0, posinf=0.0, neginf=0.0)
        if j == 0:
            assert np.all(got[j] == 0.0)
        else:
            np.testing.assert_allclose(got[j], want, atol=2e-5, err_msg=f"window {j}")
