# identified by `mems-ilc identify --from-bag RUN_DIR` from the bag of
# `mems-ilc identify config/experiments/device_b_d_sine4hz_kf_beta.yaml --backend graph --out RUN_DIR`
# (order 6, 15 ramps, 28 sine tests, 10 Hz frames, through the node graph)
/**:
  ros__parameters:
    model_gain_poly_um_per_v: [-0.00012214030518853394, 0.004885873119354936, -0.06241881395857846,
      0.30054259390159105, -0.21778233737270322, 0.13844234301021707, -0.05438092679376698]
    model_pole_rad_s: 59.908983724580864
    model_v_valid_v: [0.0, 10.0]
