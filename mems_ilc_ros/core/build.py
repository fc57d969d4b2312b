"""The camera and the estimator that camera_node and estimator_node run, built from their parameter
blocks (core/params.py); the core runner builds the very same objects from the same blocks."""
from __future__ import annotations

from .estimator import Estimator, EstimatorParams
from .vision import Camera, CameraParams


def camera_from_params(p: dict) -> Camera:
    cp = CameraParams(um_per_px=p["um_per_px"], width_px=p["width_px"], height_px=p["height_px"],
                      blur_sigma_px=p["blur_sigma_px"], background_dn=p["background_dn"],
                      pattern_dn=p["pattern_dn"], shot_noise_gain=p["shot_noise_gain"],
                      read_noise_dn=p["read_noise_dn"], jitter_um=p["jitter_um"],
                      score_threshold=p["score_threshold"], travel_min_um=p["travel_min_um"],
                      travel_max_um=p["travel_max_um"], search_margin_um=p["search_margin_um"],
                      drop_rate=p["drop_rate"], occlusion_rate=p["occlusion_rate"])
    return Camera(cp, p["n_stages"], p["seed"])


def estimator_from_params(p: dict) -> Estimator:
    keys = EstimatorParams.__dataclass_fields__
    return Estimator(EstimatorParams(**{k: p[k] for k in keys if k in p}))
