"""A plain NumPy transcription of :func:`lidia_core.score`: the reference the compiled path is held to.

It scores every (pose, landmark) pair of a batch at once, with the sets of the paper built as masks and index
arrays, straight from the library's definitions: P_FoV from :func:`lidia_core.fov.fov_mask`, P_¬occ from
:meth:`Scene.occluded_segments`, the world lights' P_illum from :func:`lidia_core.lights.illumination_mask` and
:func:`~lidia_core.lights.world_lit_sides`, camera-mounted lights from :func:`~lidia_core.lights.lit_by_mounted_light`
(headlamps first, then the others in order, as the compiled path takes them), the graded model from
:mod:`lidia_core.photometry`, and the information from :mod:`lidia_core.information`. No chunks, no kernels.
"""

from __future__ import annotations

import numpy as np

from lidia_core.fov import fov_mask
from lidia_core.geometry import camera_centers, validate_poses_T_cw
from lidia_core.information import fim_metric, summed_fim_by_pose, trace_from_offsets
from lidia_core.kernels import MIN_SQ_DISTANCE
from lidia_core.lights import (
    Spotlight,
    illumination_mask,
    lit_by_mounted_light,
    mounted_light_in_world,
    reaches_seen_side,
    shadow_length,
    world_lit_sides,
)
from lidia_core.photometry import (
    detectability,
    facing_light,
    graded_inputs,
    irradiance_from_facing,
    view_weight,
    world_irradiance_table,
)


def _is_headlamp(light) -> bool:
    return isinstance(light, Spotlight) and light.frame == "camera" and not np.any(light.position)


def reference_score(landmarks, scene, camera, T_cw, lights=(), *, metric="trace", perturbation="camera",
                    normals=None, graded=None, lighting="side") -> dict:  # fmt: skip
    """The numbers of :func:`lidia_core.score` for poses ``T_cw (B, 4, 4)``: a dict of lidia, fif, graded (B,)
    float64 (graded None without normals), n_fov, n_geo, n_lidia (B,) int64, lidia_ids (B arrays, map order),
    n_rays and lighting."""
    T = validate_poses_T_cw(T_cw)
    n = T.shape[0]
    normals, graded = graded_inputs(normals, graded, len(landmarks), scene is not None)
    applied = lighting if normals is not None else "paper"
    points, centers = landmarks.points, camera_centers(T)
    pose_idx, lm_idx = np.nonzero(fov_mask(points, T, camera))
    v_all = points[lm_idx] - centers[pose_idx]
    keep = np.einsum("ij,ij->i", v_all, v_all) >= MIN_SQ_DISTANCE  # a landmark at a camera centre is not in view
    pose_idx, lm_idx = pose_idx[keep], lm_idx[keep]
    n_fov = np.bincount(pose_idx, minlength=n)
    n_rays = 0
    if scene is not None:
        visible = ~scene.occluded_segments(points[lm_idx], centers[pose_idx])
        n_rays += int(lm_idx.size)
        geo_pose, geo_lm = pose_idx[visible], lm_idx[visible]
    else:
        geo_pose, geo_lm = pose_idx, lm_idx
    X = points[geo_lm]
    v = X - centers[geo_pose]
    d2 = np.einsum("ij,ij->i", v, v)

    world = [light for light in lights if light.frame == "world"]
    masks = [illumination_mask(landmarks, scene, light) for light in world]
    lit_sides = world_lit_sides(world, masks, points, normals, applied)  # (L, 2): as stored, flipped
    back = np.zeros(geo_lm.size, dtype=np.intp)
    if normals is not None:
        nv = np.einsum("ij,ij->i", normals[geo_lm], v)  # n·(X − C) > 0: seen from behind
        back = (nv > 0).astype(np.intp)
        cos_view = np.abs(nv) / np.sqrt(d2)
        irradiance = world_irradiance_table(world, masks, points, normals)[geo_lm, back]
    lit = lit_sides[geo_lm, back].copy()

    mounted = [light for light in lights if light.frame == "camera"]
    length = shadow_length(landmarks, scene)
    for light in sorted(mounted, key=lambda light: not _is_headlamp(light)):  # headlamps first, order kept
        directions, positions = mounted_light_in_world(light, T)
        directions = directions[geo_pose]
        positions = None if positions is None else positions[geo_pose]
        if _is_headlamp(light):  # at the optical centre: the segment is the viewing one, r = d, θ_inc = θ_view
            along = np.einsum("ij,ij->i", v, directions)
            inside = np.ones(d2.shape, bool) if light.cos_half_angle <= -1 else along >= light.cos_half_angle * np.sqrt(d2)
            lit |= inside
            if normals is not None:
                irradiance = irradiance + np.where(inside, light.intensity * cos_view / d2, 0.0)
            continue
        if normals is None:
            pending = np.flatnonzero(~lit)
        else:
            sign = np.where(back == 1, -1.0, 1.0)
            facing = sign * facing_light(normals[geo_lm], X, directions, positions)
            if applied == "side":
                reach = 1.0 if positions is None else np.linalg.norm(positions - X, axis=1)
                pending = np.flatnonzero(reaches_seen_side(facing, reach))
            else:
                pending = np.flatnonzero(~lit | (facing > 0))
        if pending.size == 0:
            continue
        got, cast = lit_by_mounted_light(X[pending], light, directions[pending],
                                         None if positions is None else positions[pending], scene, length,
                                         viewing_segment_free=True)  # fmt: skip
        n_rays += cast
        hit = pending[got]
        lit[hit] = True
        if normals is not None:
            irradiance[hit] += irradiance_from_facing(light, facing[hit], X[hit],
                                                      None if positions is None else positions[hit])  # fmt: skip

    weights = detectability(irradiance, graded) * view_weight(cos_view, graded) if normals is not None else None
    sel = np.flatnonzero(lit)
    if metric == "trace":
        info = trace_from_offsets(X, v, d2, landmarks.sigma, perturbation, landmarks.sq_norms[geo_lm], positive=True)
        fif = np.bincount(geo_pose, weights=info, minlength=n)
        lidia = np.bincount(geo_pose[sel], weights=info[sel], minlength=n)
        graded_q = np.bincount(geo_pose, weights=info * weights, minlength=n) if weights is not None else None
    else:
        C = X - v
        about = centers if perturbation == "world" else None

        def quality(rows, w=None):
            sums = summed_fim_by_pose(X[rows], C[rows], geo_pose[rows], n, landmarks.sigma, "camera", w)
            return fim_metric(sums, metric, about)

        everything = np.arange(geo_lm.size)
        fif, lidia = quality(everything), quality(sel)
        graded_q = quality(everything, weights) if weights is not None else None
    n_lidia = np.bincount(geo_pose[sel], minlength=n)
    ids = np.split(landmarks.ids[geo_lm[sel]], np.cumsum(n_lidia)[:-1])
    return dict(lidia=lidia, fif=fif, graded=graded_q, n_fov=n_fov, n_geo=np.bincount(geo_pose, minlength=n),
                n_lidia=n_lidia, lidia_ids=ids, n_rays=n_rays, lighting=applied)  # fmt: skip
