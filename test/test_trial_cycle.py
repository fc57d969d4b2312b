"""The trial cycle alone: every rule of a trial, in milliseconds, without rclpy (core/trial_cycle.py)."""
import json
import sys

import numpy as np
import pytest

from conftest import small_params
from mems_ilc_ros.core import trial_cycle as tc
from mems_ilc_ros.core.learner import Learner
from mems_ilc_ros.core.state_file import StateFile, StateFileError

LIMITS = (0.0, 10.0)


def cycle(mode="estimator", **ilc):
    p = small_params(mode=mode, trials=3)["ilc_node"]
    p.update(ilc)
    return tc.TrialCycle(p, warn=lambda _m: None)


def of(actions, kind):
    return [a for a in actions if isinstance(a, kind)]


def started(c, now=0.0):
    c.handle(tc.StageStatus(now, "boot-1", "idle", limits=LIMITS))
    out = c.handle(tc.Start(now))
    (send,) = of(out, tc.Send)
    return send


def play(c, send, now=1.0, applied=None, frames=None, boot="boot-1", done=True):
    """Feed one trial's data as the graph would: a perfect stage (x = r), camera and estimator."""
    key, lr = send.key, c.learner
    rates, r = lr.rates, lr.reference
    out = []
    out += c.handle(tc.StageStatus(now, boot, "playing", key))
    out += c.handle(tc.Applied(now, key, 0, send.u if applied is None else applied))
    out += c.handle(tc.Truth(now, key, 0, r[:, rates.truth_steps]))
    y = r[:, rates.frame_steps] if frames is None else frames
    for f in range(y.shape[1]):
        out += c.handle(tc.Frame(now, key, f, y[:, f].copy(), np.ones(y.shape[0])))
    if lr.mode == "estimator":
        out += c.handle(tc.Estimate(now, key, r.copy()))
        out += c.handle(tc.Beta(now, key, np.ones(r.shape[0]), True, np.zeros(r.shape[0], bool)))
    if done:
        out += c.handle(tc.TrialDone(now, key, boot))
    return out


def test_a_run_starts_only_when_the_stage_limits_equal_the_ilcs():
    c = cycle()
    out = c.handle(tc.Start(0.0))
    assert not of(out, tc.Send) and c.phase is tc.Phase.STARTING
    assert of(c.handle(tc.StageStatus(0.1, "b", "idle", limits=LIMITS)), tc.Send)

    c = cycle()
    c.handle(tc.StageStatus(0.0, "b", "idle", limits=(0.0, 12.0)))
    out = c.handle(tc.Start(0.0))
    assert not of(out, tc.Send) and c.phase is tc.Phase.ERROR
    text = of(out, tc.Status)[-1].text
    assert "12" in text and "10" in text and "stage_node" in text and "ilc_node" in text

    c = cycle()
    c.handle(tc.Start(0.0))
    out = c.handle(tc.Tick(c.p["wait_timeout_s"] + 1.0))
    assert c.phase is tc.Phase.ERROR and "limits not seen" in of(out, tc.Status)[-1].text


def test_a_complete_trial_is_learnt_from_and_the_next_one_sent():
    c = cycle()
    s1 = started(c)
    assert s1.key == tc.TrialId(1, 1, 1)
    out = play(c, s1)
    (metrics,) = of(out, tc.PublishMetrics)
    assert metrics.summary["trial"] == 1 and metrics.used["record_frames"] == c.learner.rates.frame_steps.size
    (s2,) = of(out, tc.Send)
    assert s2.key == tc.TrialId(1, 2, 1) and c.phase is tc.Phase.PLAYING
    out = play(c, s2)
    out = play(c, of(out, tc.Send)[0])
    assert c.phase is tc.Phase.DONE and len(c.records) == 3
    assert of(c.handle(tc.Start(5.0)), tc.Reply)[0].success is False


def test_an_input_the_ilc_did_not_send_is_never_learnt_from():
    c = cycle()
    s1 = started(c)
    forged = s1.u.copy()
    forged[:, 10] += 1.0
    out = play(c, s1, applied=forged)
    assert not of(out, tc.PublishMetrics)
    (again,) = of(out, tc.Send)
    assert again.key == tc.TrialId(1, 1, 2) and np.array_equal(again.u, s1.u)
    assert c.counts["applied_mismatch"] == 1 and c.learner.measured == []
    out = play(c, again)
    assert of(out, tc.PublishMetrics)[0].summary["refused_applied_mismatch"] == 1


def test_forged_and_foreign_messages_are_counted_and_change_nothing():
    c = cycle()
    s1 = started(c)
    for topic in ("stage/status", "camera/measurement", "stage/trial_done"):
        assert c.handle(tc.Forged(0.5, topic)) == []
    other = tc.TrialId(1, 1, 7)  # another attempt's data (a replay): ignored
    c.handle(tc.Frame(0.5, other, 1, np.array([1e6]), np.array([0.99])))
    c.handle(tc.TrialDone(0.5, other, "boot-1"))
    assert c.phase is tc.Phase.PLAYING and c.counts["forged"] == 3
    out = play(c, s1)
    assert of(out, tc.PublishMetrics)[0].summary["refused_forged"] == 3


def test_a_measurement_the_device_cannot_reach_is_rejected_like_an_occluded_frame():
    c = cycle()
    s1 = started(c)
    y = c.learner.reference[:, c.learner.rates.frame_steps].copy()
    y[0, 3] = 1e6                     # outside the field
    out = play(c, s1, frames=y)
    assert c.counts["frames_implausible"] == 1
    assert of(out, tc.PublishMetrics)  # the rest of the trial is still good
    y = np.full_like(y, 1e6)
    out = play(c, of(out, tc.Send)[0], frames=y)
    assert not of(out, tc.PublishMetrics) and of(out, tc.Send)[0].key.attempt == 2  # too few good: repeat


def test_screening_bounds_the_speed_between_frames():
    lo, hi = tc.reachable_range_um(10.0)
    frames = np.array([[0.0, 10.0, hi - 1.0, 12.0]])
    out = tc.screen_frames(frames, 10.0, 85.0, 0.001)  # 1 ms between frames: the jump is too fast
    assert np.isnan(out[0, 2]) and out[0, 3] == 12.0
    assert np.array_equal(tc.screen_frames(frames, 10.0, 85.0, 0.1), frames)


def test_too_few_good_frames_repeat_the_trial_up_to_max_repeats_then_stop():
    c = cycle(max_repeats=1)
    s = started(c)
    bad = np.full((1, c.learner.rates.frame_steps.size), np.nan)
    out = play(c, s, frames=bad)
    (s2,) = of(out, tc.Send)
    assert s2.key.attempt == 2 and np.array_equal(s2.u, s.u)
    out = play(c, s2, frames=bad)
    assert c.phase is tc.Phase.ERROR and not of(out, tc.Send)
    assert "gave up after 2 attempts" in of(out, tc.Status)[-1].text
    # ilc/start plays the failed trial again with the same input
    (s3,) = of(c.handle(tc.Start(9.0)), tc.Send)
    assert s3.key.attempt == 3 and np.array_equal(s3.u, s.u)


def test_missing_frames_wait_then_learn_from_the_rest_and_no_frames_repeat():
    c = cycle()
    s = started(c)
    out = play(c, s, frames=c.learner.reference[:, c.learner.rates.frame_steps][:, :0])
    assert not of(out, tc.Send)  # done, but no frame yet: wait
    out = c.handle(tc.Tick(1.0 + c.p["wait_timeout_s"] + 0.1))
    assert of(out, tc.Send)[0].key.attempt == 2 and c.counts["repeats"] == 1


def test_a_stage_restart_during_a_trial_plays_it_again():
    c = cycle()
    s = started(c)
    play(c, s, done=False)
    out = c.handle(tc.StageStatus(1.5, "boot-2", "idle", limits=LIMITS))
    assert of(out, tc.Send)[0].key == tc.TrialId(1, 1, 2)
    # a trial begun by one start of the stage and finished by the next is never merged
    c = cycle()
    s = started(c)
    c.handle(tc.StageStatus(0.2, "boot-1", "playing", s.key))
    out = c.handle(tc.TrialDone(1.0, s.key, "boot-9"))
    assert of(out, tc.Send)[0].key.attempt == 2


def test_a_refusal_of_this_runs_feedforward_stops_the_run():
    c = cycle()
    s = started(c)
    out = c.handle(tc.StageStatus(0.2, "boot-1", "refused", s.key, refused="shape"))
    assert c.phase is tc.Phase.ERROR and "shape" in of(out, tc.Status)[-1].text


def test_a_feedforward_not_seen_playing_is_sent_again():
    c = cycle()
    s = started(c)
    assert not of(c.handle(tc.Tick(1.0)), tc.Send)
    (again,) = of(c.handle(tc.Tick(tc.RESEND_AFTER_S + 0.1)), tc.Send)
    assert again.key == s.key and c.counts["resent"] == 1
    c.handle(tc.StageStatus(2.2, "boot-1", "queued", s.key))
    assert not of(c.handle(tc.Tick(9.0)), tc.Send)


def test_a_trial_counts_only_once_the_recorder_has_it():
    c = cycle()
    s = started(c)
    c.handle(tc.RecorderStatus(0.1, "rec-1", set(), set()))
    out = play(c, s)
    assert of(out, tc.PublishMetrics) and not of(out, tc.Send) and c.phase is tc.Phase.CONFIRMING
    out = c.handle(tc.RecorderStatus(1.2, "rec-1", {s.key}, set()))
    assert of(out, tc.Send)[0].key == tc.TrialId(1, 2, 1) and len(c.records) == 1

    # incomplete in the bag: the step is taken back and the trial played again
    s2 = of(out, tc.Send)[0]
    before = c.learner.state()
    play(c, s2, now=2.0)
    out = c.handle(tc.RecorderStatus(2.5, "rec-1", set(), {s2.key}))
    assert of(out, tc.Send)[0].key == tc.TrialId(1, 2, 2) and c.learner.state() == before

    # a restarted recorder lost it: taken back too
    s3 = of(out, tc.Send)[0]
    play(c, s3, now=3.0)
    out = c.handle(tc.RecorderStatus(3.5, "rec-2", {s.key}, set()))
    assert of(out, tc.Send)[0].key == tc.TrialId(1, 2, 3)

    # no confirmation in time: stop; ilc/start plays it again
    s4 = of(out, tc.Send)[0]
    play(c, s4, now=4.0)
    out = c.handle(tc.Tick(4.0 + c.p["wait_timeout_s"] + 0.1, recorder_present=True))
    assert c.phase is tc.Phase.ERROR and "did not confirm" in of(out, tc.Status)[-1].text


def test_reset_ends_the_run_and_its_late_data_are_ignored():
    c = cycle()
    s = started(c)
    out = c.handle(tc.Reset(0.5))
    assert c.phase is tc.Phase.IDLE and of(out, tc.Reply)[0].success
    assert not of(play(c, s, now=0.6), tc.PublishMetrics) and c.phase is tc.Phase.IDLE
    s2 = of(c.handle(tc.Start(1.0)), tc.Send)[0]
    assert s2.key == tc.TrialId(3, 1, 1)


def test_trials_cannot_go_below_the_trials_done():
    c = cycle()
    out = play(c, started(c))
    play(c, of(out, tc.Send)[0])
    assert len(c.records) == 2 and c.phase is tc.Phase.PLAYING and c.trial == 3  # trial 3 under way
    assert c.check_params(dict(c.p, trials=3)) is None
    reason = c.check_params(dict(c.p, trials=2))  # trial 3 would end the run past it
    assert reason and "below the 3 trials already done or under way" in reason
    assert "below the 3" in c.check_params(dict(c.p, trials=1))


def test_parameters_apply_from_the_next_update_and_keep_what_was_learnt():
    c = cycle()
    s = started(c)
    play(c, s)
    measured = [m.copy() for m in c.learner.measured]
    c.apply_params(dict(c.p, gamma=0.05))
    assert c.learner.gamma == 0.05 and [m.tolist() for m in c.learner.measured] == [m.tolist() for m in measured]


def test_resume_plays_the_interrupted_trial_again_once_connected(tmp_path):
    c = cycle()
    s = started(c)
    saved = c.state()
    c2 = cycle()
    out = c2.resume(json.loads(json.dumps(saved)), 10.0)
    assert not of(out, tc.Send) and c2.phase is tc.Phase.STARTING
    assert not of(c2.handle(tc.Tick(10.5, connected=True)), tc.Send)      # settling
    assert not of(c2.handle(tc.Tick(12.0, connected=False)), tc.Send)     # graph not there
    (again,) = of(c2.handle(tc.Tick(12.1, connected=True)), tc.Send)
    assert again.key == tc.TrialId(1, 1, 2) and np.array_equal(again.u, s.u)


def test_the_state_file_is_never_written_over_a_file_that_is_not_one(tmp_path):
    other = tmp_path / "notes.txt"
    other.write_text("precious\n")
    with pytest.raises(StateFileError, match="never"):
        StateFile(str(other))
    assert other.read_text() == "precious\n"
    old = tmp_path / "old.json"
    old.write_text(json.dumps({"version": 1, "run": 1}))
    with pytest.raises(StateFileError, match="version 1"):
        StateFile(str(old))
    with pytest.raises(StateFileError, match="does not exist"):
        StateFile(str(tmp_path / "no" / "state.json"))
    good = StateFile(str(tmp_path / "state.json"))
    good.save(cycle().state())
    assert StateFile(str(tmp_path / "state.json")).load()["kind"] == tc.STATE_KIND


def test_the_divergence_guard_catches_a_period_two_oscillation():
    p = small_params(trials=10)["ilc_node"]
    p.update(gamma=0.3, bound_policy="warn")
    u = np.zeros((1, Learner.from_params(p, warn=lambda _m: None).rates.steps))

    def frozen_after(errors):
        lr = Learner.from_params(p, warn=lambda _m: None)
        r = lr.reference[:, lr.rates.frame_steps]
        for j, e in enumerate(errors):
            lr.step(u, r - e, lr.reference.copy())
            if lr.frozen:
                return j + 1, lr.frozen
        return None, ""
    for low, high in ((26.0, 105.0), (25.8, 44.8)):  # the swings measured with gamma 0.3
        at, why = frozen_after([low if j % 2 == 0 else high for j in range(12)])
        assert at == 7 and "oscillation" in why
    # converging runs (monotonic, fast, alternating) and a noisy one at its floor never stop
    rng = np.random.default_rng(0)
    for errs in ([20.0 / (j + 1) for j in range(30)], [32.0 * 0.5 ** j for j in range(30)],
                 [10.0 * 0.8 ** j * (1.6 if j % 2 else 1.0) for j in range(30)],
                 list(0.3 + 0.03 * rng.standard_normal(500))):
        assert frozen_after(errs) == (None, "")


def test_gamma_beyond_the_bound_with_policy_warn_stops_learning_and_replays_the_best_input():
    from mems_ilc_ros.core.params import load_experiment
    from mems_ilc_ros.core.runner import run_core
    from mems_ilc_ros.paper import config_dir
    import os
    p = load_experiment(os.path.join(config_dir(), "paper_d_sine4hz_kf_beta.yaml"), {"duration_s": 1.0})
    p["ilc_node"].update(gamma=0.3, bound_policy="warn", trials=12)
    trials = run_core(p, progress=lambda _l: None)["trials"]
    stopped = [t["trial"] for t in trials if "oscillation" in t["learning"]]
    assert stopped and stopped[0] <= 8
    after = [t["rms_10hz_um"] for t in trials if t["trial"] > stopped[0]]
    assert max(after) < 1.2 * min(t["rms_10hz_um"] for t in trials)  # the best input, no more swings


def test_the_cycle_and_the_core_runner_import_no_rclpy():
    import subprocess
    code = ("import sys; import mems_ilc_ros.core.trial_cycle, mems_ilc_ros.core.runner; "
            "sys.exit(1 if any(m.split('.')[0] == 'rclpy' for m in sys.modules) else 0)")
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


def test_a_core_run_of_the_command_line_loads_no_rclpy(tmp_path):
    """`mems-ilc run --backend core` end to end (its error reporting and its camera commands' parser
    too) without ROS: it loaded rclpy and the message packages, 0.1 s of its 0.9 s."""
    import os
    import subprocess
    from mems_ilc_ros.paper import config_dir
    cfg = os.path.join(config_dir(), "paper_d_sine4hz_kf_beta.yaml")
    code = ("import gc, sys; from mems_ilc_ros import cli; "
            f"code = cli.main(['run', {cfg!r}, '--out', {str(tmp_path / 'run')!r}, '--backend', 'core']); "
            "ros = sorted({m.split('.')[0] for m in sys.modules} & {'rclpy', 'rosidl_parser', 'diagnostic_msgs', "
            "'sensor_msgs', 'std_msgs'}); print(ros, gc.get_freeze_count()); sys.exit(code or (1 if ros else 0))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert res.returncode == 0, res.stdout + res.stderr
    assert (tmp_path / "run" / "summary.json").exists()
    # the one run of the process: its imports' objects left out of the exit's garbage collection
    assert int(res.stdout.split()[-1]) > 10000, res.stdout
