# Experiment B (paper, section VI-A): 4 Hz offset sine 25 + 9.5 sin(2 pi 4 t) um over 2 s, the same
# 10 Hz P-type ILC (gamma = 0.1), 10 trials. Paper: 1.3 um at 10 Hz, 6.4 um at 100 Hz, max 13.8 um.
/**:
  ros__parameters:
    experiment: paper_b_sine4hz_10hz
    seed: 0
    n_stages: 1
    control_rate_hz: 1000.0
    camera_rate_hz: 10.0
    ground_truth_rate_hz: 100.0
    duration_s: 2.0
    v_max_v: 10.0
/**/stage_node:
  ros__parameters:
    true_gain: 0.978
    true_shape_slope_per_v: 0.015
    wear_per_trial: 0.0002
    contact_spread: 0.001
/**/camera_node:
  ros__parameters:
    um_per_px: 0.35
    jitter_um: 0.22
/**/estimator_node:
  ros__parameters:
    beta_correction: false
/**/ilc_node:
  ros__parameters:
    mode: measurement
    gamma: 0.1
    trials: 10
    first_input: zero
    reference_kind: offset_sine
    reference_offset_um: 25.0
    reference_amplitude_um: 9.5
    reference_frequency_hz: 4.0
