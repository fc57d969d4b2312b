# As device_b_d_sine4hz_kf_beta.yaml, but trial 1 plays the model's dynamic inverse of eq. 1 from rest (first_input:
# model_inverse) instead of 0 V: what a model is for before any trial has been measured.
# Device B: a simulated stage the paper's eq. 1-2 do not describe (true pole 60 rad/s, static map
# 0.9 h(u) (1 + 0.03 (u - 4.5)), wear and contact spread), run with D's method (section VI-B) and the
# paper's model (the model_* defaults). device_b_d_sine4hz_kf_beta_identified.yaml runs the same with
# the model identified from this device (`mems-ilc identify` on this file writes config/models/device_b.yaml).
/**:
  ros__parameters:
    experiment: device_b_d_sine4hz_kf_beta_model_start
    seed: 0
    n_stages: 1
    control_rate_hz: 1000.0
    camera_rate_hz: 10.0
    ground_truth_rate_hz: 100.0
    duration_s: 2.0
    v_max_v: 10.0
/**/stage_node:
  ros__parameters:
    true_gain: 0.9
    true_shape_slope_per_v: 0.03
    true_shape_pivot_v: 4.5
    true_pole_rad_s: 60.0
    wear_per_trial: 0.0002
    contact_spread: 0.001
/**/camera_node:
  ros__parameters:
    um_per_px: 0.35
    jitter_um: 0.22
    travel_max_um: 240.0   # the identification's ramps reach 0.9 h(10 V) (1 + 0.03 x 5.5) = 224 um
/**/estimator_node:
  ros__parameters:
    q_um2: 0.0001
    r_um2: 0.0625
    beta_correction: true
    beta_update: paper
    beta_alpha: 0.2
    beta_tol_um: 0.005
/**/ilc_node:
  ros__parameters:
    mode: estimator
    gamma: 0.07
    trials: 15
    first_input: model_inverse
    reference_kind: offset_sine
    reference_offset_um: 25.0
    reference_amplitude_um: 9.5
    reference_frequency_hz: 4.0
