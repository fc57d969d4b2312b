# identified by `mems-ilc identify config/experiments/device_b_d_sine4hz_kf_beta.yaml` (order 6, 15 ramps, 28 sine tests, 10 Hz frames)
/**:
  ros__parameters:
    model_gain_poly_um_per_v:
    - -0.00012463501886984037
    - 0.004963666742179728
    - -0.06338755844291767
    - 0.3066659526089913
    - -0.23835583465610627
    - 0.1687346297564683
    - -0.06951658269179854
    model_pole_rad_s: 59.78893220297157
    model_v_valid_v:
    - 0.0
    - 10.0
