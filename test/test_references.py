import numpy as np
import pytest

from mems_ilc_ros.core import references as ref


def test_grid_and_shapes():
    g = ref.TimeGrid(1000.0, 2.0)
    assert g.steps == 2000 and len(g.t) == 2001
    with pytest.raises(ref.ReferenceError):
        ref.TimeGrid(1000.0, 0.0005)


def test_half_sine_and_offset_sine():
    g = ref.TimeGrid(1000.0, 4.0)
    r = ref.half_sine(g, 30.0)
    assert r[0] == 0 and abs(r[-1]) < 1e-9 and r.max() == pytest.approx(30.0)
    g2 = ref.TimeGrid(1000.0, 2.0)
    s = ref.offset_sine(g2, 25.0, 9.5, 4.0)
    assert s[0] == pytest.approx(25.0)
    assert s[62] == pytest.approx(25 + 9.5 * np.sin(2 * np.pi * 4 * 0.062))
    r4 = ref.build(g2, "offset_sine", offset_um=25, amplitude_um=9.5, frequency_hz=4, n_stages=3,
                   phase_step_rad=np.pi / 2)
    assert r4.shape == (3, 2001)
    assert r4[1, 0] == pytest.approx(25 + 9.5)
    # device 1 run on its own (first_index 1) has the phase it has in the array
    r1 = ref.build(g2, "offset_sine", offset_um=25, amplitude_um=9.5, frequency_hz=4, n_stages=1,
                   phase_step_rad=np.pi / 2, first_index=1)
    np.testing.assert_array_equal(r1[0], r4[1])


def test_csv_reference(tmp_path):
    g = ref.TimeGrid(100.0, 1.0)
    p = tmp_path / "r.csv"
    p.write_text("t_s,r_um\n0,0\n0.5,10\n1.0,0\n")
    r = ref.from_csv(g, str(p))
    assert r[50] == pytest.approx(10.0) and r[25] == pytest.approx(5.0)


@pytest.mark.parametrize("body,msg", [
    ("t_s,r_um\n0,0\n2.0,1\n", "longer than the trial"),
    ("t_s,r_um\n0,0\n0.5,1\n", "shorter than the trial"),
    ("t_s,r_um\n0,0\nabc,1\n1,2\n", "is not"),
    ("t_s,r_um\n0,0\n0.5,1\n0.4,2\n1,0\n", "must increase"),
    ("t_s,r_um\n0.2,0\n1,1\n", "must start"),
])
def test_bad_csv_is_a_clear_error(tmp_path, body, msg):
    p = tmp_path / "bad.csv"
    p.write_text(body)
    with pytest.raises(ref.ReferenceError, match=msg):
        ref.from_csv(ref.TimeGrid(100.0, 1.0), str(p))


def test_unknown_kind():
    with pytest.raises(ref.ReferenceError, match="unknown reference kind"):
        ref.build(ref.TimeGrid(100.0, 1.0), "square")


def test_stage_tick_steps_real_time_fast_short_trials_and_images():
    from mems_ilc_ros.core.rates import Rates, tick_steps

    def steps(duration_s=2.0, images=False, **stage):
        p = dict({"control_rate_hz": 1000.0, "tick_s": 0.1, "real_time_factor": 0.0, "fast_tick_s": 0.5}, **stage)
        rates = Rates.from_params({"control_rate_hz": 1000.0, "duration_s": duration_s, "camera_rate_hz": 10.0,
                                   "ground_truth_rate_hz": 100.0})
        return tick_steps(p, rates, images_read=lambda: images)

    assert steps() == 500                              # as fast as it goes: fast_tick_s
    assert steps(real_time_factor=1.0) == 100          # at real time: tick_s
    assert steps(images=True) == 100                   # frames published: one frame per tick
    assert steps(duration_s=0.5) == 250                # at most half the trial
    assert steps(duration_s=0.1) == 100                # never below tick_s, even for a short trial
    assert steps(fast_tick_s=0.0) == 100               # 0: tick_s
    assert steps(tick_s=2.0) == 2000                   # never less than tick_s
    assert steps(fast_tick_s=0.05) == 100
    asked = []
    p = {"control_rate_hz": 1000.0, "tick_s": 0.1, "real_time_factor": 1.0, "fast_tick_s": 0.5}
    rates = Rates.from_params({"control_rate_hz": 1000.0, "duration_s": 2.0, "camera_rate_hz": 10.0,
                               "ground_truth_rate_hz": 100.0})
    assert tick_steps(p, rates, images_read=lambda: asked.append(1)) == 100 and not asked  # not asked at real time
