"""Scoring a wire request on a map held in memory (not in a store), with the handlers the engine uses."""

from __future__ import annotations

from lidia_service.handlers import quality_response, request_options, score_arrays
from lidia_service.schemas import QualityRequest, QualityResponse, poses_to_T_cw


def score_stored(stored, request: QualityRequest) -> QualityResponse:
    """The response :meth:`lidia_service.engine.Engine.score` gives for ``request`` on ``stored`` (one chunk)."""
    options = request_options(request)
    T_cw = poses_to_T_cw(request.poses, request.camera_frame)
    result = score_arrays(stored, T_cw, request.lights, options)
    return quality_response(stored, result, options, request.camera_frame, request.lights)
