# identified by `mems-ilc identify config/experiments/device_b_d_sine4hz_kf_beta.yaml`
# (order 6, 15 ramps, 28 sine tests, 10 Hz frames)
/**:
  ros__parameters:
    model_gain_poly_um_per_v: [-0.00012214036759556162, 0.004885875019699828, -0.062418835616998875,
      0.30054270601256733, -0.2177825787516408, 0.13844240041444733, -0.054380571093860276]
    model_pole_rad_s: 59.908983677394296
    model_v_valid_v: [0.0, 10.0]
