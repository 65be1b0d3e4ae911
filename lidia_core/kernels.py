"""Compiled per-pair kernels of :func:`lidia_core.quality.score` (numba, ahead of Embree and after it).

Frames and units: world frame, metres, float64, except the ray arrays, which are in the scene's normalised
float32 frame (:meth:`lidia_core.raycast.Scene.normalized`).

Scoring does a few dozen floating-point operations per (pose, landmark) pair around one Embree ray. As NumPy
array expressions those cost about 40 ns a pair on one core (gathers, temporaries, several passes over memory),
a third to a half of Embree's own time per ray; fused into one loop they cost a few. These loops are the one
implementation of the scoring model:

- :func:`fov_pairs` walks a chunk's (pose, landmark) pairs once: the field-of-view test of eq. (20), and for
  each pair inside it the occlusion ray (landmark → camera, the first epsilon skipped) and its indices;
- :func:`mounted_light_rays`, once per camera-mounted light away from the optical centre: the P_geo pairs that
  light may still change and their shadow rays (Embree casts them; the free ones are lit);
- :func:`accumulate` takes Embree's answers and sums, per pose, the FIM (its trace, or the 6 × 6 matrix for
  the other metrics) over P_geo (FIF), over P_LIDIA, and weighted by the graded model, with the counts.

They release the GIL, so chunks run on every core at once. Each is a literal transcription of the NumPy
expressions it replaces (:func:`lidia_core.fov.fov_mask`, :meth:`lidia_core.raycast.Scene.segment_rays`,
:func:`lidia_core.information.trace_from_offsets`, :func:`lidia_core.photometry.detectability` and
:func:`~lidia_core.photometry.view_weight`); ``tests/core/test_kernels.py`` holds them to it. They are compiled
on first use (under a second to several seconds each) and cached on disk by numba, beside this file or in the
user's cache directory (``NUMBA_CACHE_DIR`` moves it); later processes load them in a fraction of that. Their
inputs are passed read-only (:func:`lidia_core.geometry.read_only`): numba compiles one version per argument type,
and writability is part of the type.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

#: Squared distance (m²) under which a landmark counts as at the camera centre: no bearing, not in view. Above
#: it, σ⁻²/d² stays finite for every σ a map may have (σ ≥ 1e-12 rad).
MIN_SQ_DISTANCE = 1e-200


def _compiled(**options):
    """``numba.njit(nogil=True, cache=True, **options)``; where no cache location is writable (a read-only
    install without a home directory), numba refuses to cache and the kernel is compiled in memory instead."""

    def wrap(fn):
        try:
            return njit(nogil=True, cache=True, **options)(fn)
        except RuntimeError:  # "cannot cache function …: no locator available"
            return njit(nogil=True, **options)(fn)

    return wrap


@_compiled(inline="always")
def _pose_planes(T_cw, b, intrinsics, p, centers):
    """Pose b's camera centre ``C = −R_cwᵀ t_cw`` into ``centers[b]`` and its four field-of-view half-spaces
    ``n_k·X + c_k ≥ 0`` into p (4, 4): the rows of :func:`lidia_core.fov.fov_normals` with ``c_k = −n_k·C``."""
    fx, fy, px, py, width, height = (
        intrinsics[0],
        intrinsics[1],
        intrinsics[2],
        intrinsics[3],
        intrinsics[4],
        intrinsics[5],
    )
    for i in range(3):
        centers[b, i] = -(T_cw[b, 0, i] * T_cw[b, 0, 3] + T_cw[b, 1, i] * T_cw[b, 1, 3] + T_cw[b, 2, i] * T_cw[b, 2, 3])
    for i in range(3):
        r1, r2, r3 = T_cw[b, 0, i], T_cw[b, 1, i], T_cw[b, 2, i]
        p[0, i] = fx * r1 + px * r3
        p[1, i] = (width - px) * r3 - fx * r1
        p[2, i] = fy * r2 + py * r3
        p[3, i] = (height - py) * r3 - fy * r2
    for j in range(4):
        p[j, 3] = -(p[j, 0] * centers[b, 0] + p[j, 1] * centers[b, 1] + p[j, 2] * centers[b, 2])


@_compiled(inline="always")
def _in_view(p, x, y, z):
    """Whether (x, y, z) lies in the four half-spaces p (4, 4) of :func:`_pose_planes` (borders included)."""
    for j in range(4):
        if p[j, 0] * x + p[j, 1] * y + p[j, 2] * z + p[j, 3] < 0.0:
            return False
    return True


@_compiled()
def fov_mask(points, T_cw, intrinsics, out):
    """P_FoV of eq. (20) as a mask: ``out[b, l]`` for pose b and landmark l, with the arithmetic of
    :func:`fov_pairs` (so both agree on the image border). A landmark at the camera centre counts as inside.

    points : (L, 3) float64; T_cw : (B, 4, 4) float64; intrinsics : (6,) float64; out : (B, L) bool, out
    """
    p = np.empty((4, 4))
    centers = np.empty((T_cw.shape[0], 3))
    for b in range(T_cw.shape[0]):
        _pose_planes(T_cw, b, intrinsics, p, centers)
        for m in range(points.shape[0]):
            out[b, m] = _in_view(p, points[m, 0], points[m, 1], points[m, 2])


@_compiled(inline="always")
def _segment_ray(points32, m, ex, ey, ez, eps, origins, directions, tfar, k):
    """Ray k: landmark m → the camera centre (ex, ey, ez), in the normalised float32 frame, the first ``eps``
    skipped at the landmark end (as :meth:`lidia_core.raycast.Scene.segment_rays`)."""
    one, zero, tiny = np.float32(1.0), np.float32(0.0), np.float32(1e-30)
    ox, oy, oz = points32[m, 0], points32[m, 1], points32[m, 2]
    dx, dy, dz = ex - ox, ey - oy, ez - oz
    length = np.float32(math.sqrt(dx * dx + dy * dy + dz * dz))
    skip = eps / max(length, tiny)
    origins[k, 0] = ox + dx * skip
    origins[k, 1] = oy + dy * skip
    origins[k, 2] = oz + dz * skip
    directions[k, 0] = dx
    directions[k, 1] = dy
    directions[k, 2] = dz
    tfar[k] = max(one - skip, zero)


@_compiled()
def fov_pairs(points, l0, l1, T_cw, intrinsics, frame, points32, eps, with_rays, centers, pose_out, lm_out,
              origins, directions, tfar, n_fov):  # fmt: skip
    """P_FoV pairs of poses × landmarks ``l0:l1``, in pose-major order, and their occlusion rays.

    The field of view is the four half-spaces ``n_k·(X − C) ≥ 0`` of :func:`lidia_core.fov.fov_normals`
    (u ≥ 0, u ≤ W, v ≥ 0, v ≤ H multiplied through by the depth).

    points      : (L, 3) float64, world
    T_cw        : (B, 4, 4) float64; intrinsics : (6,) float64, fx, fy, cx, cy, width, height
    frame       : (4,) float64, the normalised frame: the scene's centre and diameter
    points32    : (L, 3) float32, the landmarks in the normalised frame
    eps         : float32, the surface epsilon in the normalised frame (skipped at the landmark end)
    with_rays   : whether to write origins, directions and tfar (no scene: nothing to cast)
    centers     : (B, 3) float64, out: the camera centres ``C = −R_cwᵀ t_cw`` (a landmark at a centre is dropped)
    pose_out, lm_out : (N,) int64, out: the pairs' pose (0…B−1) and landmark (l0…l1−1) indices
    origins, directions : (N, 3) float32, out; tfar : (N,) float32, out (as :meth:`Scene.segment_rays`)
    n_fov       : (B,) int64, out: |P_FoV| of each pose within the chunk
    returns     : the number of pairs written
    """
    k = 0
    p = np.empty((4, 4))
    for b in range(T_cw.shape[0]):
        _pose_planes(T_cw, b, intrinsics, p, centers)
        cx, cy, cz = centers[b, 0], centers[b, 1], centers[b, 2]
        ex = np.float32((cx - frame[0]) / frame[3])
        ey = np.float32((cy - frame[1]) / frame[3])
        ez = np.float32((cz - frame[2]) / frame[3])
        count = 0
        for m in range(l0, l1):
            x, y, z = points[m, 0], points[m, 1], points[m, 2]
            if not _in_view(p, x, y, z):
                continue
            ox, oy, oz = x - cx, y - cy, z - cz
            if ox * ox + oy * oy + oz * oz < MIN_SQ_DISTANCE:  # at the optical centre: no bearing, not in view
                continue
            count += 1
            pose_out[k] = b
            lm_out[k] = m
            if with_rays:
                _segment_ray(points32, m, ex, ey, ez, eps, origins, directions, tfar, k)
            k += 1
        n_fov[b] = count
    return k


@_compiled(inline="always")
def _tanh(a):
    """tanh through one exp, ``(1 − e)/(1 + e)`` with ``e = exp(−2|a|)`` and a's sign: within 3e-16 of libm's
    tanh (absolute; the curves only use it so) at a third of its cost."""
    e = math.exp(-2.0 * abs(a))
    t = (1.0 - e) / (1.0 + e)
    return t if a >= 0.0 else -t


@_compiled(inline="always")
def _curve(x, curve):
    """The normalised logistic of :func:`lidia_core.photometry._normalized_logistic`: ``curve`` holds its centre,
    1/(2·width), scale and offset; ``clip(scale·tanh((x − centre)/(2·width)) − offset, 0, 1)``."""
    t = _tanh((x - curve[0]) * curve[1]) * curve[2] - curve[3]
    return min(max(t, 0.0), 1.0)


@_compiled(inline="always")
def _pair_fim(F, px, py, pz, vx, vy, vz, d2, scale):
    """F ← scale/d² · AᵀPA of :mod:`lidia_core.information` for lever arm p and offset v = X − C:
    ``[[I, −[p]×], [[p]×, ‖p‖²I − ppᵀ]] − q qᵀ`` with ``q = (u, p × u)``, ``u = v/‖v‖``. F : (6, 6) float64."""
    d = math.sqrt(d2)
    ux, uy, uz = vx / d, vy / d, vz / d
    q0, q1, q2 = ux, uy, uz
    q3, q4, q5 = py * uz - pz * uy, pz * ux - px * uz, px * uy - py * ux
    pp = px * px + py * py + pz * pz
    w = scale / d2
    # M: identity, the cross-product blocks, ‖p‖²I − ppᵀ
    F[0, 0] = F[1, 1] = F[2, 2] = 1.0
    F[0, 1] = F[0, 2] = F[1, 0] = F[1, 2] = F[2, 0] = F[2, 1] = 0.0
    F[0, 3], F[0, 4], F[0, 5] = 0.0, pz, -py  # −[p]×
    F[1, 3], F[1, 4], F[1, 5] = -pz, 0.0, px
    F[2, 3], F[2, 4], F[2, 5] = py, -px, 0.0
    for i in range(3):
        for j in range(3):
            F[3 + j, i] = F[i, 3 + j]  # [p]× = (−[p]×)ᵀ
    F[3, 3], F[3, 4], F[3, 5] = pp - px * px, -px * py, -px * pz
    F[4, 3], F[4, 4], F[4, 5] = -py * px, pp - py * py, -py * pz
    F[5, 3], F[5, 4], F[5, 5] = -pz * px, -pz * py, pp - pz * pz
    q = (q0, q1, q2, q3, q4, q5)
    for i in range(6):
        for j in range(6):
            F[i, j] = (F[i, j] - q[i] * q[j]) * w


@_compiled(inline="always")
def _pair_information(F, points, centers, sq_norms, b, m, world_perturbation, full, inv_sigma2):
    """Landmark m seen from pose b: the offset X − C (three floats), its squared length, and the information of
    the pair: its 6 × 6 FIM into F when ``full`` (then the trace returned is 0), else the FIM's trace under the
    world perturbation (lever arm X) or the camera one (lever arm X − C)."""
    x, y, z = points[m, 0], points[m, 1], points[m, 2]
    vx, vy, vz = x - centers[b, 0], y - centers[b, 1], z - centers[b, 2]
    d2 = vx * vx + vy * vy + vz * vz
    info = 0.0
    if full:
        _pair_fim(F, vx, vy, vz, vx, vy, vz, d2, inv_sigma2)
    elif world_perturbation:
        pu = x * vx + y * vy + z * vz
        info = ((pu * pu / d2 + sq_norms[m] + 2.0) / d2) * inv_sigma2
    else:
        info = (2.0 / d2 + 2.0) * inv_sigma2
    return vx, vy, vz, d2, info


@_compiled(inline="always")
def _seen_side(graded, normals, m, vx, vy, vz, d2):
    """The side of landmark m's surface that a camera at offset ``v = X − C`` sees: 1 when it sees the back
    (``n·(X − C) > 0``), else 0, and the cosine of the view angle (0 and 0 without ``graded``: no normals)."""
    if not graded:
        return 0, 0.0
    nv = normals[m, 0] * vx + normals[m, 1] * vy + normals[m, 2] * vz  # > 0: seen from behind
    return (1 if nv > 0.0 else 0), abs(nv) / math.sqrt(d2)


@_compiled(inline="always")
def _lit_by_world_and_lamps(b, m, side, vx, vy, vz, d2, cos_view, lit_world, lamp_axes, lamp_cos, lamp_intensity,
                            irradiance, with_energy):  # fmt: skip
    """Whether the world-fixed lights or a headlamp light landmark m for pose b on its seen ``side``, and (with
    ``with_energy``) the irradiance they give it: the world lights' from the table, plus each headlamp's
    ``I · cos θ_view / d²`` (the lamp is at the optical centre: its incidence is the view angle, r = d)."""
    lit = lit_world[2 * m + side]  # the world lights that reach the side this camera sees
    energy = irradiance[2 * m + side] if with_energy else 0.0
    n_lamps = lamp_cos.shape[0]
    if n_lamps:
        d = math.sqrt(d2)
        for h in range(n_lamps):
            along = vx * lamp_axes[b, h, 0] + vy * lamp_axes[b, h, 1] + vz * lamp_axes[b, h, 2]
            if lamp_cos[h] <= -1.0 or along >= lamp_cos[h] * d:  # θ = π: every direction
                lit = True
                energy += lamp_intensity[h] * cos_view / d2
    return lit, energy


@_compiled()
def mounted_light_rays(n, occluded, use_occlusion, pose_idx, lm_idx, points, centers, lit_world, lamp_axes,
                       lamp_cos, lamp_intensity, graded, side_rule, normals, grazing, light_dirs, light_pos, is_sun,
                       cos_half, intensity, length, frame, surface_eps, with_rays, extra_lit, pair_out, gain_out,
                       origins, directions, tfar):  # fmt: skip
    """The pairs a camera-mounted light away from the optical centre may light, and their shadow rays: the first
    pass of such a light (Embree casts the rays, then the caller marks the pairs whose ray is free).

    Of the first ``n`` pairs of :func:`fov_pairs` that are in P_geo, those the light may still change:

    - binary model (no ``graded``): the pairs no light lights yet (the world lights, the headlamps, the mounted
      lights before this one: ``extra_lit``);
    - graded model: every pair whose seen side the light faces (``side_rule``: ``facing ≥ −grazing · reach``, the
      rule of :func:`lidia_core.lights.reaches_seen_side`), or under the paper's rule the pairs not lit yet and
      those facing it (``facing > 0``), for its irradiance;

    and of those, the ones in its cone (a spotlight, eq. 23; a sun has none). Their segment landmark → light (a
    spotlight's position, or ``length`` towards a sun) is written as :meth:`lidia_core.raycast.Scene.segment_rays`
    writes it, in float64 then float32.

    light_dirs  : (B, 3) float64 unit, the light's axis (a sun: the way its light travels) at each pose
    light_pos   : (B, 3) float64, its position at each pose (unused for a sun)
    frame       : (4,) float64, the scene's centre and diameter; surface_eps : the scene's epsilon, metres
    with_rays   : whether there is a mesh (else the candidates are lit as they are, and no ray is written)
    extra_lit   : (N,) bool, the pairs the mounted lights before this one lit
    pair_out    : (N,) int64, out: the candidates' pair indices; gain_out : (N,) float64, out: the irradiance each
                  would receive, ``I · max(0, facing)`` (a sun) or ``I · max(0, facing) / r³`` (a spotlight)
    origins, directions : (N, 3) float32, out; tfar : (N,) float32, out
    other arguments as for :func:`accumulate`
    returns     : the number of candidates written
    """
    c = 0
    inv = 1.0 / frame[3]
    for k in range(n):
        if use_occlusion and occluded[k]:
            continue
        b = pose_idx[k]
        m = lm_idx[k]
        x, y, z = points[m, 0], points[m, 1], points[m, 2]
        vx, vy, vz = x - centers[b, 0], y - centers[b, 1], z - centers[b, 2]
        d2 = vx * vx + vy * vy + vz * vz
        side, cos_view = _seen_side(graded, normals, m, vx, vy, vz, d2)
        if is_sun:
            tx, ty, tz = -light_dirs[b, 0], -light_dirs[b, 1], -light_dirs[b, 2]
            reach = 1.0
        else:
            tx, ty, tz = light_pos[b, 0] - x, light_pos[b, 1] - y, light_pos[b, 2] - z
            reach = math.sqrt(tx * tx + ty * ty + tz * tz)
        facing = 0.0
        if graded:
            facing = normals[m, 0] * tx + normals[m, 1] * ty + normals[m, 2] * tz
            if side == 1:  # the normal turned towards the camera
                facing = -facing
        if graded and side_rule:
            pending = facing >= -grazing * reach
        else:  # the pairs no light lights yet (and, for the graded model, those facing this light)
            lit, _ = _lit_by_world_and_lamps(b, m, side, vx, vy, vz, d2, cos_view, lit_world, lamp_axes, lamp_cos,
                                             lamp_intensity, lit_world, False)  # fmt: skip
            pending = not (lit or extra_lit[k]) or (graded and facing > 0.0)
        if not pending:
            continue
        if not is_sun:  # eq. (23): within the cone (the lamp → landmark direction against the axis)
            if reach <= 0.0:
                continue
            if cos_half > -1.0:
                along = -(tx * light_dirs[b, 0] + ty * light_dirs[b, 1] + tz * light_dirs[b, 2])
                if not along >= cos_half * reach:
                    continue
        gain = max(facing, 0.0) * intensity
        if not is_sun:  # facing = r·cos θ_inc, so E = I · facing / r³
            gain /= max(reach * reach, 1e-300) ** 1.5
        pair_out[c] = k
        gain_out[c] = gain
        if with_rays:
            if is_sun:
                ex, ey, ez = x + tx * length, y + ty * length, z + tz * length
            else:
                ex, ey, ez = light_pos[b, 0], light_pos[b, 1], light_pos[b, 2]
            sx, sy, sz = ex - x, ey - y, ez - z
            span = math.sqrt(sx * sx + sy * sy + sz * sz)
            skip = surface_eps / span if span > 0.0 else 1.0
            origins[c, 0] = np.float32(((x - frame[0]) + sx * skip) * inv)
            origins[c, 1] = np.float32(((y - frame[1]) + sy * skip) * inv)
            origins[c, 2] = np.float32(((z - frame[2]) + sz * skip) * inv)
            directions[c, 0] = np.float32(sx * inv)
            directions[c, 1] = np.float32(sy * inv)
            directions[c, 2] = np.float32(sz * inv)
            tfar[c] = np.float32(max(1.0 - skip, 0.0))
        c += 1
    return c


@_compiled()
def accumulate(n, occluded, use_occlusion, pose_idx, lm_idx, points, centers, sq_norms, world_perturbation,
               inv_sigma2, lit_world, lamp_axes, lamp_cos, lamp_intensity, graded, normals, irradiance,
               detect_table, detect_curve, view_curve, with_extra, extra_lit, extra_energy, select_weighted, full,
               sums, fims, n_geo, n_lidia, selected):  # fmt: skip
    """Per-pose sums over the first ``n`` pairs of :func:`fov_pairs`, after Embree.

    occluded    : (N,) bool, Embree's answer per pair (read only when ``use_occlusion``)
    points      : (L, 3) float64; centers : (B, 3) float64; sq_norms : (L,) float64, ‖X‖²
    world_perturbation : the paper's perturbation (lever arm X; trace ``(2 + ‖X‖² + (X·u)²)/d²``), else the
                  camera frame's (lever arm X − C; trace ``2/d² + 2``); inv_sigma2 : σ⁻²
    lit_world   : (2L,) bool, ⋃ P_illum of the world-fixed lights per landmark and side (``2l`` as stored,
                  ``2l + 1`` flipped, as :func:`lidia_core.lights.world_lit_sides`; the side is read only when
                  ``graded``, else ``2l``). A headlamp reaches the side its camera sees under either rule
    lamp_axes   : (B, H, 3) float64, the axes of H headlamps (spotlights at the optical centre) at each pose;
                  lamp_cos : (H,) cosines of their half-angles; lamp_intensity : (H,)
    graded      : whether to weight by the graded model; then normals : (L, 3) float64 unit;
                  irradiance : (2L,) float64, the world lights' irradiance per landmark and side (``2l`` as
                  stored, ``2l + 1`` flipped); detect_table : (2L,) float64, its detectability (used when
                  no camera-mounted light adds to it); detect_curve, view_curve : (4,) float64, see :func:`_curve`
    with_extra  : the other camera-mounted lights' results per pair (:func:`mounted_light_rays`): extra_lit (N,)
                  bool, lit by one of them; extra_energy (N,) float64, their irradiance (read when ``graded``)
    select_weighted : ``selected`` marks the pairs of positive graded weight instead of P_LIDIA
    full        : sum the 6 × 6 FIMs into ``fims`` (3, B, 6, 6), else their traces into ``sums`` (3, B); the
                  three rows are FIF (P_geo), LIDIA (P_LIDIA) and graded; both are added to. The FIMs are
                  summed about each pose's camera centre (lever arm X − C) under either perturbation:
                  :func:`lidia_core.information.fim_metric` takes them back to the world origin
    n_geo, n_lidia : (B,) int64, added to
    selected    : (N,) bool, out: whether each pair is in P_LIDIA (for the landmark ids)
    """
    per_pair_energy = lamp_cos.shape[0] > 0 or with_extra  # else the table's detectability holds
    F = np.empty((6, 6))
    for k in range(n):
        if use_occlusion and occluded[k]:
            selected[k] = False
            continue
        b = pose_idx[k]
        m = lm_idx[k]
        vx, vy, vz, d2, info = _pair_information(F, points, centers, sq_norms, b, m, world_perturbation, full,
                                                 inv_sigma2)  # fmt: skip
        side, cos_view = _seen_side(graded, normals, m, vx, vy, vz, d2)
        lit, energy = _lit_by_world_and_lamps(b, m, side, vx, vy, vz, d2, cos_view, lit_world, lamp_axes, lamp_cos,
                                              lamp_intensity, irradiance, graded and per_pair_energy)  # fmt: skip
        if with_extra:
            lit = lit or extra_lit[k]
            if graded:
                energy += extra_energy[k]
        weight = 0.0
        if graded:
            detect = _curve(energy, detect_curve) if per_pair_energy else detect_table[2 * m + side]
            weight = detect * _curve(min(max(cos_view, 0.0), 1.0), view_curve)
        n_geo[b] += 1
        selected[k] = weight > 0.0 if select_weighted else lit
        if lit:
            n_lidia[b] += 1
        if full:
            for i in range(6):
                for j in range(6):
                    fims[0, b, i, j] += F[i, j]
                    if lit:
                        fims[1, b, i, j] += F[i, j]
                    if graded:
                        fims[2, b, i, j] += F[i, j] * weight
        else:
            sums[0, b] += info
            if lit:
                sums[1, b] += info
            if graded:
                sums[2, b] += info * weight


@_compiled()
def accumulate_sets(n, occluded, use_occlusion, pose_idx, lm_idx, points, centers, sq_norms, world_perturbation,
                    inv_sigma2, lit_sets, graded, normals, detect_sets, view_curve, full, sums, fims, n_geo,
                    n_lidia):  # fmt: skip
    """:func:`accumulate` for K light sets of world-fixed lights at once (no camera-mounted light), over the same
    pairs: each pair's FIM (or its trace), viewing side and view weight are computed once, then each set adds
    them where it lights the landmark, weighted by its own detectability. Per set, the additions are those
    :func:`accumulate` makes, in the same order, so each set's sums are the same bits.

    lit_sets    : (2L, K) bool, ⋃ P_illum of each set's lights for each side of each landmark (``2l`` as stored,
                  ``2l + 1`` flipped; landmark-major: a pair reads one row)
    detect_sets : (2L, K) float64, each set's detectability per landmark and side (read when ``graded``)
    sums        : (K, 3, B) float64 (traces) or fims : (K, 3, B, 6, 6) float64 (``full``), added to; FIF (row 0)
                  is the same for every set and summed into set 0's only
    n_geo       : (B,) int64, added to (the same for every set); n_lidia : (K, B) int64, added to
    other arguments as for :func:`accumulate`
    """
    n_sets = lit_sets.shape[1]
    F = np.empty((6, 6))
    for k in range(n):
        if use_occlusion and occluded[k]:
            continue
        b = pose_idx[k]
        m = lm_idx[k]
        vx, vy, vz, d2, info = _pair_information(F, points, centers, sq_norms, b, m, world_perturbation, full,
                                                 inv_sigma2)  # fmt: skip
        side, cos_view = _seen_side(graded, normals, m, vx, vy, vz, d2)
        view = _curve(min(max(cos_view, 0.0), 1.0), view_curve) if graded else 0.0
        n_geo[b] += 1
        for s in range(n_sets):
            lit = lit_sets[2 * m + side, s]  # the set's world lights that reach the side this camera sees
            weight = detect_sets[2 * m + side, s] * view if graded else 0.0
            if lit:
                n_lidia[s, b] += 1
            if full:
                for i in range(6):
                    for j in range(6):
                        if s == 0:
                            fims[0, 0, b, i, j] += F[i, j]
                        if lit:
                            fims[s, 1, b, i, j] += F[i, j]
                        if graded:
                            fims[s, 2, b, i, j] += F[i, j] * weight
            else:
                if s == 0:
                    sums[0, 0, b] += info
                if lit:
                    sums[s, 1, b] += info
                if graded:
                    sums[s, 2, b] += info * weight


@_compiled()
def first_bad_pose(T, tolerance):
    """The first pose whose last row is not ``[0, 0, 0, 1]`` (within 1e-9) or whose rotation block is not
    orthonormal with determinant +1 (``|R·Rᵀ − I|`` and ``|det R − 1|`` within ``tolerance``).

    T       : (B, 4, 4) float64
    returns : (index, 1 for the last row, 2 for the rotation, 3 for a NaN or infinity anywhere in the batch, which
              is looked for first), or (−1, 0) when every pose is fine
    """
    for b in range(T.shape[0]):
        for i in range(4):
            for j in range(4):
                if not math.isfinite(T[b, i, j]):
                    return b, 3
    for b in range(T.shape[0]):
        if abs(T[b, 3, 0]) > 1e-9 or abs(T[b, 3, 1]) > 1e-9 or abs(T[b, 3, 2]) > 1e-9 or abs(T[b, 3, 3] - 1.0) > 1e-9:
            return b, 1
        for i in range(3):
            for k in range(3):
                dot = T[b, i, 0] * T[b, k, 0] + T[b, i, 1] * T[b, k, 1] + T[b, i, 2] * T[b, k, 2]
                if abs(dot - (1.0 if i == k else 0.0)) > tolerance:
                    return b, 2
        det = (
            T[b, 0, 0] * (T[b, 1, 1] * T[b, 2, 2] - T[b, 1, 2] * T[b, 2, 1])
            - T[b, 0, 1] * (T[b, 1, 0] * T[b, 2, 2] - T[b, 1, 2] * T[b, 2, 0])
            + T[b, 0, 2] * (T[b, 1, 0] * T[b, 2, 1] - T[b, 1, 1] * T[b, 2, 0])
        )
        if abs(det - 1.0) > tolerance:
            return b, 2
    return -1, 0


# ---------------------------------------------------------------------------------------------------------------
# Culling for the fast visibility mode (:mod:`lidia_core.culling`): a coarse depth image per pose, and a walk of
# the landmark tree that drops whole boxes of landmarks outside the field of view or behind that image.


@_compiled(inline="always")
def _centre32(T_cw, b, frame):
    """Pose b's camera centre ``C = −R_cwᵀ t_cw`` in the normalised frame, as three float32."""
    c = np.empty(3)
    for i in range(3):
        c[i] = -(T_cw[b, 0, i] * T_cw[b, 0, 3] + T_cw[b, 1, i] * T_cw[b, 1, 3] + T_cw[b, 2, i] * T_cw[b, 2, 3])
    return (np.float32((c[0] - frame[0]) / frame[3]), np.float32((c[1] - frame[1]) / frame[3]),
            np.float32((c[2] - frame[2]) / frame[3]))  # fmt: skip


@_compiled(inline="always")
def _grid_ray(T_cw, b, x, y, frame, origin, origins, directions, k):
    """Ray k from pose b's centre ``origin`` along ``R_cwᵀ (x, y, 1)`` (normalised image coordinates), divided by
    the scene's diameter: Embree's distance along it is the z-depth in metres."""
    origins[k, 0], origins[k, 1], origins[k, 2] = origin
    for a in range(3):
        directions[k, a] = np.float32((T_cw[b, 0, a] * x + T_cw[b, 1, a] * y + T_cw[b, 2, a]) / frame[3])


@_compiled()
def depth_rays(T_cw, intrinsics, frame, ws, hs, origins, directions):
    """Rays from each camera centre through a ``hs × ws`` grid of image points, in the normalised frame.

    The grid's points are ``u_i = i·W/(ws − 1)``, ``v_j = j·H/(hs − 1)`` (the image's corners included). Each
    direction is ``R_cwᵀ ((u − cx)/fx, (v − cy)/fy, 1)`` divided by the scene's diameter, so the distance Embree
    returns along it is the z-depth of the hit in metres.

    T_cw       : (B, 4, 4) float64; intrinsics : (6,) float64; frame : (4,) float64, centre and diameter
    origins    : (B·hs·ws, 3) float32, out; directions : (B·hs·ws, 3) float32, out (pose-major, then rows)
    """
    fx, fy, px, py, width, height = intrinsics[0], intrinsics[1], intrinsics[2], intrinsics[3], intrinsics[4], intrinsics[5]
    k = 0
    for b in range(T_cw.shape[0]):
        origin = _centre32(T_cw, b, frame)
        for j in range(hs):
            y = (j * height / (hs - 1) - py) / fy
            for i in range(ws):
                _grid_ray(T_cw, b, (i * width / (ws - 1) - px) / fx, y, frame, origin, origins, directions, k)
                k += 1


@_compiled(inline="always")
def _bends(depth, b, j, i, ws, hs, tolerance):
    """Whether the surface seen at grid point (j, i) of pose b is not one plane with its four neighbours: the
    inverse depth of a plane is affine in the image, so its second differences vanish; at an edge (a depth step,
    a crease, a gap) they do not. Points on the grid's border compare along the border only."""
    w = 1.0 / depth[b, j, i]
    if 0 < i < ws - 1:
        a, c = 1.0 / depth[b, j, i - 1], 1.0 / depth[b, j, i + 1]
        if abs(a - 2.0 * w + c) > tolerance * (abs(a) + 2.0 * abs(w) + abs(c)):
            return True
    if 0 < j < hs - 1:
        a, c = 1.0 / depth[b, j - 1, i], 1.0 / depth[b, j + 1, i]
        if abs(a - 2.0 * w + c) > tolerance * (abs(a) + 2.0 * abs(w) + abs(c)):
            return True
    return False


@_compiled()
def bent_texels(depth, ws, hs, tolerance, texel_ref):
    """Number the texels of each pose's depth grid at a corner of which the surface bends (:func:`_bends`): an
    edge may pass between their grid points, and they are sampled again, finer.

    depth     : (B, hs, ws) float32
    texel_ref : (B, hs − 1, ws − 1) int64, out: the texel's number among those (pose-major), or −1
    returns   : how many there are
    """
    bends = np.empty((hs, ws), dtype=np.bool_)
    n = 0
    for b in range(depth.shape[0]):
        for j in range(hs):
            for i in range(ws):
                bends[j, i] = _bends(depth, b, j, i, ws, hs, tolerance)
        for j in range(hs - 1):
            for i in range(ws - 1):
                if bends[j, i] or bends[j, i + 1] or bends[j + 1, i] or bends[j + 1, i + 1]:
                    texel_ref[b, j, i] = n
                    n += 1
                else:
                    texel_ref[b, j, i] = -1
    return n


@_compiled()
def fine_rays(T_cw, intrinsics, frame, ws, hs, texel_ref, r, slot, origins, directions):
    """:func:`depth_rays` through the points of an r times finer grid that lie on the numbered texels of
    :func:`bent_texels` but not on the depth grid, each point once (neighbouring texels share their edges' points).

    slot    : (B, (hs − 1)·r + 1, (ws − 1)·r + 1) int64, out: each fine point's ray, or −1 (not cast)
    returns : the rays written
    """
    fx, fy, px, py, width, height = intrinsics[0], intrinsics[1], intrinsics[2], intrinsics[3], intrinsics[4], intrinsics[5]
    du, dv = width / ((ws - 1) * r), height / ((hs - 1) * r)
    k = 0
    for b in range(T_cw.shape[0]):
        origin = _centre32(T_cw, b, frame)
        slot[b] = -1
        for j in range(hs - 1):
            for i in range(ws - 1):
                if texel_ref[b, j, i] < 0:
                    continue
                for fj in range(j * r, j * r + r + 1):
                    for fi in range(i * r, i * r + r + 1):
                        if (fj % r == 0 and fi % r == 0) or slot[b, fj, fi] >= 0:
                            continue  # a point of the depth grid, or one cast for a neighbour
                        slot[b, fj, fi] = k
                        _grid_ray(T_cw, b, (fi * du - px) / fx, (fj * dv - py) / fy, frame, origin, origins,
                                  directions, k)  # fmt: skip
                        k += 1
    return k


@_compiled()
def gather_fine(depth, texel_ref, r, slot, distances, fine):
    """Each numbered texel's (r + 1) × (r + 1) finer grid: the depth grid's values at its corners, the rays of
    :func:`fine_rays` elsewhere.

    fine : (n, r + 1, r + 1) float32, out
    """
    for b in range(texel_ref.shape[0]):
        for j in range(texel_ref.shape[1]):
            for i in range(texel_ref.shape[2]):
                q = texel_ref[b, j, i]
                if q < 0:
                    continue
                for sj in range(r + 1):
                    for si in range(r + 1):
                        fj, fi = j * r + sj, i * r + si
                        if fj % r == 0 and fi % r == 0:
                            fine[q, sj, si] = depth[b, fj // r, fi // r]
                        else:
                            fine[q, sj, si] = distances[slot[b, fj, fi]]


@_compiled(inline="always")
def _fine_bends(fine, q, sj, si, r, tolerance):
    """:func:`_bends` at point (sj, si) of the finer grid q (within it: points on its border compare along the
    border only)."""
    w = 1.0 / fine[q, sj, si]
    if 0 < si < r:
        a, c = 1.0 / fine[q, sj, si - 1], 1.0 / fine[q, sj, si + 1]
        if abs(a - 2.0 * w + c) > tolerance * (abs(a) + 2.0 * abs(w) + abs(c)):
            return True
    if 0 < sj < r:
        a, c = 1.0 / fine[q, sj - 1, si], 1.0 / fine[q, sj + 1, si]
        if abs(a - 2.0 * w + c) > tolerance * (abs(a) + 2.0 * abs(w) + abs(c)):
            return True
    return False


@_compiled(inline="always")
def _build_pyramid(depth, b, ws, hs, texel_ref, fine, tolerance, pyramid, strict, offsets, widths, heights, bends):
    """Max pyramid of pose b's depth grid at the finer grid's resolution (r cells per texel and axis).

    Level 0: in a texel where the surface is one plane, every cell holds the largest depth of the texel's four
    corners (a plane's depth over the texel lies between its corners'); in a texel sampled finer, a cell holds the
    largest depth of its four finer corners, or +inf where the surface bends at one of them (an edge passes
    there: what lies behind it is left to rays). Level l + 1 holds the largest of level l's 2 × 2 cells below it.
    Returns the number of levels."""
    r = fine.shape[1] - 1
    nw, nh = (ws - 1) * r, (hs - 1) * r
    offsets[0], widths[0], heights[0] = 0, nw, nh
    for j in range(hs - 1):
        for i in range(ws - 1):
            q = texel_ref[b, j, i]
            if q < 0:
                m = max(max(depth[b, j, i], depth[b, j, i + 1]), max(depth[b, j + 1, i], depth[b, j + 1, i + 1]))
                for sj in range(r):
                    for si in range(r):
                        pyramid[(j * r + sj) * nw + i * r + si] = m
                        strict[(j * r + sj) * nw + i * r + si] = m
                continue
            for sj in range(r + 1):
                for si in range(r + 1):
                    bends[sj, si] = _fine_bends(fine, q, sj, si, r, tolerance)
            for sj in range(r):
                for si in range(r):
                    m = max(max(fine[q, sj, si], fine[q, sj, si + 1]), max(fine[q, sj + 1, si], fine[q, sj + 1, si + 1]))
                    pyramid[(j * r + sj) * nw + i * r + si] = m
                    if bends[sj, si] or bends[sj, si + 1] or bends[sj + 1, si] or bends[sj + 1, si + 1]:
                        m = np.float32(np.inf)
                    strict[(j * r + sj) * nw + i * r + si] = m
    level = 0
    while nw > 1 or nh > 1:
        pw, ph, po = nw, nh, offsets[level]
        nw, nh = (pw + 1) // 2, (ph + 1) // 2
        level += 1
        o = po + pw * ph
        offsets[level], widths[level], heights[level] = o, nw, nh
        for j in range(nh):
            for i in range(nw):
                m = pyramid[po + (2 * j) * pw + 2 * i]
                if 2 * i + 1 < pw:
                    m = max(m, pyramid[po + (2 * j) * pw + 2 * i + 1])
                if 2 * j + 1 < ph:
                    m = max(m, pyramid[po + (2 * j + 1) * pw + 2 * i])
                    if 2 * i + 1 < pw:
                        m = max(m, pyramid[po + (2 * j + 1) * pw + 2 * i + 1])
                pyramid[o + j * nw + i] = m
    return level + 1


@_compiled(inline="always")
def _max_depth(pyramid, offsets, widths, heights, n_levels, t0, t1, s0, s1):
    """The largest depth over level-0 texels [t0, t1] (columns) × [s0, s1] (rows), read from the coarsest
    level at which the range spans at most 2 × 2 texels (a superset of it: conservative)."""
    level = 0
    while level + 1 < n_levels and ((t1 >> level) - (t0 >> level) > 1 or (s1 >> level) - (s0 >> level) > 1):
        level += 1
    o, w, h = offsets[level], widths[level], heights[level]
    m = np.float32(0.0)
    for j in range(s0 >> level, min(s1 >> level, h - 1) + 1):
        for i in range(t0 >> level, min(t1 >> level, w - 1) + 1):
            m = max(m, pyramid[o + j * w + i])
    return m


@_compiled(inline="always")
def _box_in_view(p, lo, hi, node):
    """(wholly inside, wholly outside) the field of view's four half-spaces p (4, 4) of :func:`_pose_planes`, for
    the box ``lo[node]…hi[node]``: outside when one half-space has all of it outside, inside when all have it in."""
    inside = True
    for j in range(4):
        vmax = p[j, 3]
        vmin = p[j, 3]
        for a in range(3):
            s, t = p[j, a] * lo[node, a], p[j, a] * hi[node, a]
            vmax += max(s, t)
            vmin += min(s, t)
        if vmax < 0.0:
            return False, True
        if vmin < 0.0:
            inside = False
    return inside, False


@_compiled()
def culled_pairs(points, lo, hi, leaf_size, n_tree_levels, T_cw, b0, intrinsics, frame, points32, eps, with_rays,
                 write_rays, depth, ws, hs, texel_ref, fine, bend_tolerance, margin_rel, margin_abs, centers, pose_out, lm_out,
                 origins, directions, tfar, n_fov, k0):  # fmt: skip
    """:func:`fov_pairs` over the whole map for poses ``b0…``, without the landmarks that the landmark tree and the
    depth grid rule out: boxes of the tree outside the field of view (exact), boxes wholly behind the depth grid
    over their image footprint, and single landmarks behind the four grid points around their image point (by
    more than ``margin_rel · depth + margin_abs``). Pairs keep :func:`fov_pairs`' order and rays.

    lo, hi      : (2P − 1, 3) float64, the boxes of a complete binary tree over P leaves of ``leaf_size``
                  consecutive landmarks (heap order: node n's children are 2n + 1 and 2n + 2); empty boxes have
                  lo > hi. n_tree_levels : log2(P) + 1
    depth       : (B, hs, ws) float32, the z-depth of each pose's grid (:func:`depth_rays`), used when ``with_rays``
    texel_ref, fine : the finer grids of the texels where the surface bends (:func:`bent_texels`), (B, hs − 1,
                  ws − 1) int64 and (n, r + 1, r + 1) float32 z-depths (:func:`fine_rays`)
    bend_tolerance : see :func:`_bends`; where the surface bends within a finer grid, nothing behind is culled
    n_fov       : (B,) int64, out: |P_FoV| of each pose (landmarks of boxes found hidden wholly inside the field
                  of view counted whole; hidden boxes across its border are not looked into: not counted)
    with_rays   : whether there is a mesh (then the depth grid culls); write_rays : whether to write the rays
    k0          : pairs already written (the output arrays are filled from there)
    returns     : (the first pose not done, the pairs written in all); a pose that does not fit in the output
                  arrays is not done (the caller grows them and calls again from that pose)
    """
    fx, fy, px, py = intrinsics[0], intrinsics[1], intrinsics[2], intrinsics[3]
    width, height = intrinsics[4], intrinsics[5]
    n_points = points.shape[0]
    capacity = pose_out.shape[0]
    p = np.empty((4, 4))
    r = fine.shape[1] - 1
    nw0, nh0 = (ws - 1) * r, (hs - 1) * r  # level-0 cells of the pyramid
    du, dv = width / nw0, height / nh0
    pyramid = np.empty(2 * (nw0 + 2) * (nh0 + 2), dtype=np.float32)
    strict = np.empty(nw0 * nh0, dtype=np.float32)
    bends = np.empty((r + 1, r + 1), dtype=np.bool_)
    offsets = np.empty(64, np.int64)
    widths = np.empty(64, np.int64)
    heights = np.empty(64, np.int64)
    stack = np.empty(4 * n_tree_levels + 8, np.int64)
    leaf_depth = n_tree_levels - 1
    k = k0
    for b in range(b0, T_cw.shape[0]):
        k_pose = k
        _pose_planes(T_cw, b, intrinsics, p, centers)
        cx, cy, cz = centers[b, 0], centers[b, 1], centers[b, 2]
        ex = np.float32((cx - frame[0]) / frame[3])
        ey = np.float32((cy - frame[1]) / frame[3])
        ez = np.float32((cz - frame[2]) / frame[3])
        n_levels = _build_pyramid(depth, b, ws, hs, texel_ref, fine, bend_tolerance, pyramid, strict, offsets, widths, heights, bends) if with_rays else 0
        count = 0
        top = 0
        stack[0], stack[1] = 0, 0  # node, depth
        top = 2
        full = False
        while top > 0:
            top -= 2
            node, d = stack[top], stack[top + 1]
            if lo[node, 0] > hi[node, 0]:
                continue  # no landmarks
            inside, outside = _box_in_view(p, lo, hi, node)
            if outside:
                continue
            first = (node - ((1 << d) - 1)) << (leaf_depth - d)
            m0 = first * leaf_size
            m1 = min((first + (1 << (leaf_depth - d))) * leaf_size, n_points)
            if with_rays:
                # Behind the depth grid: the box's nearest depth beyond the farthest grid depth over its footprint.
                zmin = T_cw[b, 2, 3]
                for a in range(3):
                    zmin += min(T_cw[b, 2, a] * lo[node, a], T_cw[b, 2, a] * hi[node, a])
                if zmin > 0.0:
                    umin, umax, vmin_, vmax_ = np.inf, -np.inf, np.inf, -np.inf
                    for c in range(8):
                        X = hi[node, 0] if c & 1 else lo[node, 0]
                        Y = hi[node, 1] if c & 2 else lo[node, 1]
                        Z = hi[node, 2] if c & 4 else lo[node, 2]
                        xc = T_cw[b, 0, 0] * X + T_cw[b, 0, 1] * Y + T_cw[b, 0, 2] * Z + T_cw[b, 0, 3]
                        yc = T_cw[b, 1, 0] * X + T_cw[b, 1, 1] * Y + T_cw[b, 1, 2] * Z + T_cw[b, 1, 3]
                        zc = T_cw[b, 2, 0] * X + T_cw[b, 2, 1] * Y + T_cw[b, 2, 2] * Z + T_cw[b, 2, 3]
                        u, v = fx * xc / zc + px, fy * yc / zc + py
                        umin, umax = min(umin, u), max(umax, u)
                        vmin_, vmax_ = min(vmin_, v), max(vmax_, v)
                    t0 = min(max(int(math.floor(umin / du)), 0), nw0 - 1)
                    t1 = min(max(int(math.ceil(umax / du)) - 1, t0), nw0 - 1)
                    s0 = min(max(int(math.floor(vmin_ / dv)), 0), nh0 - 1)
                    s1 = min(max(int(math.ceil(vmax_ / dv)) - 1, s0), nh0 - 1)
                    far = _max_depth(pyramid, offsets, widths, heights, n_levels, t0, t1, s0, s1)
                    if zmin > far * (1.0 + margin_rel) + margin_abs:
                        if inside:
                            count += m1 - m0
                        continue
            if d < leaf_depth:
                stack[top], stack[top + 1] = 2 * node + 2, d + 1  # right below left: leaves come in order
                stack[top + 2], stack[top + 3] = 2 * node + 1, d + 1
                top += 4
                continue
            for m in range(m0, m1):
                x, y, z = points[m, 0], points[m, 1], points[m, 2]
                if not _in_view(p, x, y, z):
                    continue
                ox, oy, oz = x - cx, y - cy, z - cz
                if ox * ox + oy * oy + oz * oz < MIN_SQ_DISTANCE:
                    continue
                count += 1
                if with_rays:
                    zc = T_cw[b, 2, 0] * x + T_cw[b, 2, 1] * y + T_cw[b, 2, 2] * z + T_cw[b, 2, 3]
                    xc = T_cw[b, 0, 0] * x + T_cw[b, 0, 1] * y + T_cw[b, 0, 2] * z + T_cw[b, 0, 3]
                    yc = T_cw[b, 1, 0] * x + T_cw[b, 1, 1] * y + T_cw[b, 1, 2] * z + T_cw[b, 1, 3]
                    t = min(max(int((fx * xc / zc + px) / du), 0), nw0 - 1)
                    s = min(max(int((fy * yc / zc + py) / dv), 0), nh0 - 1)
                    if zc > strict[s * nw0 + t] * (1.0 + margin_rel) + margin_abs:
                        continue  # behind the surface over its cell
                if k >= capacity:
                    full = True
                    break
                pose_out[k] = b
                lm_out[k] = m
                if write_rays:
                    _segment_ray(points32, m, ex, ey, ez, eps, origins, directions, tfar, k)
                k += 1
            if full:
                break
        if full:
            return b, k_pose
        n_fov[b] = count
    return T_cw.shape[0], k


@_compiled()
def fov_count(points, lo, hi, leaf_size, n_tree_levels, T_cw, intrinsics, n_fov):
    """|P_FoV| of each pose (:func:`fov_pairs`' count: landmarks at a camera centre left out), from the landmark
    tree of :func:`culled_pairs`: boxes wholly inside the field of view are counted whole.

    n_fov : (B,) int64, out
    """
    n_points = points.shape[0]
    p = np.empty((4, 4))
    centers = np.empty((T_cw.shape[0], 3))
    stack = np.empty(4 * n_tree_levels + 8, np.int64)
    leaf_depth = n_tree_levels - 1
    for b in range(T_cw.shape[0]):
        _pose_planes(T_cw, b, intrinsics, p, centers)
        cx, cy, cz = centers[b, 0], centers[b, 1], centers[b, 2]
        count = 0
        stack[0], stack[1] = 0, 0
        top = 2
        while top > 0:
            top -= 2
            node, d = stack[top], stack[top + 1]
            if lo[node, 0] > hi[node, 0]:
                continue
            inside, outside = _box_in_view(p, lo, hi, node)
            if outside:
                continue
            first = (node - ((1 << d) - 1)) << (leaf_depth - d)
            m0 = first * leaf_size
            m1 = min((first + (1 << (leaf_depth - d))) * leaf_size, n_points)
            box_c = 0.0  # the box's squared distance from the centre: a landmark there is left out
            for a in range(3):
                c = (cx, cy, cz)[a]
                if c < lo[node, a]:
                    box_c += (lo[node, a] - c) ** 2
                elif c > hi[node, a]:
                    box_c += (c - hi[node, a]) ** 2
            if inside and box_c >= MIN_SQ_DISTANCE:
                count += m1 - m0
                continue
            if d < leaf_depth:
                stack[top], stack[top + 1] = 2 * node + 2, d + 1
                stack[top + 2], stack[top + 3] = 2 * node + 1, d + 1
                top += 4
                continue
            for m in range(m0, m1):
                x, y, z = points[m, 0], points[m, 1], points[m, 2]
                if _in_view(p, x, y, z):
                    ox, oy, oz = x - cx, y - cy, z - cz
                    if ox * ox + oy * oy + oz * oz >= MIN_SQ_DISTANCE:
                        count += 1
        n_fov[b] = count
