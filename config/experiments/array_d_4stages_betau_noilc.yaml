# Beyond the paper: an array of 4 stages in one 1280x1024 frame, each with its own gain (3 % spread),
# shape error (0.005 /V spread around 0.015 /V) and wear rate (50 % spread), and a reference a quarter
# period (pi/2) after its neighbour's. One stage_node drives all four, camera_node finds all four tips in
# every frame; estimator and ILC run per stage. Method: beta(u) per stage and the norm-optimal ILC
# (beyond_d_sine4hz_kf_betau_noilc.yaml). Device i of this array run alone: first_stage_index i, n_stages 1.
/**:
  ros__parameters:
    experiment: array_d_4stages_betau_noilc
    seed: 0
    n_stages: 4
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
    stage_gain_spread: 0.03
    stage_shape_spread_per_v: 0.005
    stage_wear_spread: 0.5
/**/camera_node:
  ros__parameters:
    um_per_px: 0.35
    jitter_um: 0.22
/**/estimator_node:
  ros__parameters:
    q_um2: 0.0001
    r_um2: 0.0625
    beta_correction: true
    beta_update: paper
    beta_alpha: 0.2
    beta_tol_um: 0.005
    beta_model: affine
/**/ilc_node:
  ros__parameters:
    mode: estimator
    gamma: 0.07
    trials: 15
    first_input: zero
    reference_kind: offset_sine
    reference_offset_um: 25.0
    reference_amplitude_um: 9.5
    reference_frequency_hz: 4.0
    reference_phase_step_rad: 1.5707963267948966
    ilc_law: norm_optimal
    norm_lambda: 0.1
