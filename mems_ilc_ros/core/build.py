"""The camera and the estimator that camera_node and estimator_node run, built from their parameter
blocks (core/params.py); the core runner builds the very same objects from the same blocks."""
from __future__ import annotations

from .estimator import Estimator, EstimatorParams
from .params import from_schema
from .vision import Camera, CameraParams, CutTemplate


def camera_from_params(p: dict) -> Camera:
    cp = from_schema(CameraParams, p)
    template = CutTemplate.load(p["template_file"]) if p.get("template_file") else None
    return Camera(cp, p["n_stages"], p["seed"], template=template)


def estimator_from_params(p: dict) -> Estimator:
    return Estimator(from_schema(EstimatorParams, p))
