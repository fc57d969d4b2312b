# Experiment A (paper, section VI-A): 4 s half-sine of 30 um, P-type ILC from 10 Hz frames alone,
# gamma = 0.1, 15 trials. Paper: 0.40 um RMS at 10 Hz, 0.79 um at 100 Hz.
/**:
  ros__parameters:
    experiment: paper_a_halfsine_10hz
    seed: 0
    n_stages: 1
    control_rate_hz: 1000.0
    camera_rate_hz: 10.0
    ground_truth_rate_hz: 100.0
    duration_s: 4.0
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
    trials: 15
    first_input: zero
    reference_kind: half_sine
    reference_amplitude_um: 30.0
