"""Per-landmark Fisher information of a bearing measurement, eq. (10)–(14), and scalar metrics of sums.

Frames and units: world frame, metres; the bearing noise σ is in radians.

The paper's Jacobian (13) is ``J = (1/‖X^c‖)(I − ffᵀ) R_cw [−I₃ | [X]×]`` for a world-frame perturbation
δξ^w = (δρ, δω). Because ``R_cwᵀ (I − ffᵀ) R_cw = I − uuᵀ`` with ``u = (X − C)/‖X − C‖`` the unit bearing in
world axes, the rotation drops out of ``JᵀJ``::

    FIM = σ⁻² / d² · AᵀPA,   A = [−I₃ | [p]×],   P = I − uuᵀ,   d = ‖X − C‖

with ``p = X`` for the paper's world-frame perturbation. Expanded with ``m = p × u`` and ``q = (u, m)``::

    AᵀPA = [[I, −[p]×], [[p]×, ‖p‖²I − ppᵀ]] − q qᵀ,     trace(AᵀPA) = 2 + ‖p‖² + (p·u)²

so the information depends only on the camera *position* and the landmark; the orientation matters only
through which landmarks are visible.

``perturbation="camera"`` is the right (body-frame) perturbation ``T_wc ← T_wc·exp(δξ)``. Its FIM is the same
expression with ``p = X − C`` rotated by ``blockdiag(R_cw, R_cw)``, a similarity: trace, log-det and the
eigenvalues are those of the expression with ``p = X − C``, which this module returns. It does not depend on
where the world origin is; its trace is ``σ⁻² (2/d² + 2)`` per landmark.

Metrics of a summed FIM: ``trace`` (the paper's, additive over landmarks), ``logdet`` and ``min_eig``. A sum of
fewer than three landmarks, or of landmarks on one line through the camera, is rank-deficient: ``logdet`` is
then −inf and ``min_eig`` is 0. Rank deficiency is declared when the smallest eigenvalue is at most 1e-10 of
the largest.

Moving the lever arms' origin from 0 to a point c maps ``A`` to ``A·N`` with ``N = [[I, [c]×], [0, I]]``
(det N = 1), so the FIM about c is ``Nᵀ F N``: the same rank and log-determinant, other eigenvalues. Summed about
the origin, a map a kilometre from it has entries of order ‖X‖² ≈ 1e6 beside ones of order 1, and float64
loses the log-determinant (it came out −inf). So the full 6 × 6 sums are formed about each pose's camera centre
(``p = X − C``, the expression of the camera perturbation), where they are well conditioned; ``logdet`` and the
rank test are taken there, and ``min_eig`` of the world perturbation, which does depend on the origin, from
``N⁻ᵀ F_C N⁻¹`` (:func:`fim_metric` with ``centers``). The trace needs no such care (it is a sum of per-landmark
closed forms).
"""

from __future__ import annotations

import numpy as np

from lidia_core.errors import InvalidInput
from lidia_core.kernels import MIN_SQ_DISTANCE

METRICS = ("trace", "logdet", "min_eig")
PERTURBATIONS = ("world", "camera")

#: Relative eigenvalue floor under which a summed FIM counts as rank-deficient.
RANK_TOLERANCE = 1e-10

_SUM_BLOCK = 65_536


def check_metric(metric: str) -> str:
    if metric not in METRICS:
        raise InvalidInput("metric", f"must be one of {', '.join(METRICS)}; got {metric!r}")
    return metric


def check_perturbation(perturbation: str) -> str:
    if perturbation not in PERTURBATIONS:
        raise InvalidInput("perturbation", f"must be 'world' or 'camera'; got {perturbation!r}")
    return perturbation


def _lever_arms(points: np.ndarray, centers: np.ndarray, perturbation: str) -> np.ndarray:
    return points if perturbation == "world" else points - centers


def pair_trace(points: np.ndarray, centers: np.ndarray, sigma: float, perturbation: str = "world") -> np.ndarray:
    """Trace of each landmark's FIM seen from each camera centre.

    points  : (P, 3) float64, world
    centers : (P, 3) or (3,) float64, world
    returns : (P,) float64; 0 where a landmark coincides with the camera
    """
    v = points - centers
    return trace_from_offsets(points, v, np.einsum("ij,ij->i", v, v), sigma, perturbation)


def trace_from_offsets(
    points: np.ndarray,
    offsets: np.ndarray,
    d2: np.ndarray,
    sigma: float,
    perturbation: str = "world",
    sq_norms: np.ndarray | None = None,
    positive: bool = False,
) -> np.ndarray:
    """:func:`pair_trace` from the offsets ``v = X − C`` and ``d² = ‖v‖²`` a caller already holds.

    points, offsets : (P, 3) float64; d2 : (P,) float64; returns (P,) float64, 0 where d² = 0
    sq_norms        : (P,) float64 ‖X‖² if the caller has them (saves a pass)
    positive        : the caller guarantees d² > 0 everywhere (saves the guard)
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        if perturbation == "camera":
            tr = 2.0 / d2
            tr += 2.0
        else:
            tr = np.einsum("ij,ij->i", points, offsets)
            tr *= tr
            tr /= d2  # (p·u)²
            tr += np.einsum("ij,ij->i", points, points) if sq_norms is None else sq_norms
            tr += 2.0
            tr /= d2
    if not positive:
        tr = np.where(d2 >= MIN_SQ_DISTANCE, tr, 0.0)
    if sigma != 1.0:
        tr /= sigma**2
    return tr


def pair_fim(points: np.ndarray, centers: np.ndarray, sigma: float, perturbation: str = "world") -> np.ndarray:
    """Each landmark's 6 × 6 FIM (translation first, then rotation) seen from each camera centre.

    points  : (P, 3) float64, world
    centers : (P, 3) or (3,) float64, world
    returns : (P, 6, 6) float64, symmetric positive semi-definite of rank 2; zeros where d² < MIN_SQ_DISTANCE
    """
    v = points - centers
    d2 = np.einsum("ij,ij->i", v, v)
    ok = d2 >= MIN_SQ_DISTANCE
    with np.errstate(divide="ignore", invalid="ignore"):
        w = np.where(ok, 1.0 / (sigma**2 * d2), 0.0)
        u = v / np.sqrt(np.where(ok, d2, 1.0))[:, None]
    p = _lever_arms(points, centers, perturbation)
    p = np.broadcast_to(p, v.shape)
    q = np.concatenate([u, np.cross(p, u)], axis=1)
    S = np.zeros((v.shape[0], 3, 3))
    S[:, 0, 1], S[:, 0, 2], S[:, 1, 2] = -p[:, 2], p[:, 1], -p[:, 0]
    S[:, 1, 0], S[:, 2, 0], S[:, 2, 1] = p[:, 2], -p[:, 1], p[:, 0]
    F = np.empty((v.shape[0], 6, 6))
    F[:, :3, :3] = np.eye(3)
    F[:, :3, 3:] = -S
    F[:, 3:, :3] = S
    F[:, 3:, 3:] = np.einsum("p,ij->pij", np.einsum("pi,pi->p", p, p), np.eye(3)) - np.einsum("pi,pj->pij", p, p)
    F -= np.einsum("pi,pj->pij", q, q)
    return F * w[:, None, None]


def sum_by_pose(values: np.ndarray, pose_idx: np.ndarray, n_poses: int) -> np.ndarray:
    """Sums of per-pair values grouped by pose.

    values   : (P, ...) float64
    pose_idx : (P,) int, sorted ascending
    returns  : (n_poses, ...) float64
    """
    out = np.zeros((n_poses,) + values.shape[1:])
    for a in range(0, values.shape[0], _SUM_BLOCK):
        idx = pose_idx[a : a + _SUM_BLOCK]
        starts = np.flatnonzero(np.r_[True, idx[1:] != idx[:-1]])
        out[idx[starts]] += np.add.reduceat(values[a : a + _SUM_BLOCK], starts, axis=0)
    return out


def summed_fim_by_pose(
    points: np.ndarray,
    centers: np.ndarray,
    pose_idx: np.ndarray,
    n_poses: int,
    sigma: float,
    perturbation: str,
    weights: np.ndarray | None = None,
) -> np.ndarray:
    """Σ of :func:`pair_fim` (times ``weights``, if given) over the pairs of each pose, in blocks to bound memory.

    points, centers : (P, 3) float64, pair-aligned; pose_idx : (P,) int sorted; weights : (P,) float64 or None
    returns         : (n_poses, 6, 6) float64
    """
    out = np.zeros((n_poses, 6, 6))
    for a in range(0, points.shape[0], _SUM_BLOCK):
        sl = slice(a, a + _SUM_BLOCK)
        fim = pair_fim(points[sl], centers[sl], sigma, perturbation)
        if weights is not None:
            fim *= weights[sl, None, None]
        out += sum_by_pose(fim, pose_idx[sl], n_poses)
    return out


def _origin_change(shift: np.ndarray, n_batch: int, sign: float) -> np.ndarray:
    """``N = [[I, sign·[shift]×], [0, I]]`` per row of ``shift``, ``(B, 6, 6) float64``: sign +1 gives the change of
    origin of the module's docstring, −1 its inverse."""
    shift = np.broadcast_to(shift, (n_batch, 3)) * sign
    n = np.zeros((n_batch, 6, 6))
    n[:, np.arange(6), np.arange(6)] = 1.0
    x, y, z = shift[:, 0], shift[:, 1], shift[:, 2]
    n[:, 0, 4], n[:, 0, 5] = -z, y  # [s]× in the translation rows, rotation columns
    n[:, 1, 3], n[:, 1, 5] = z, -x
    n[:, 2, 3], n[:, 2, 4] = -y, x
    return n


def shift_lever_arms(fim: np.ndarray, shift: np.ndarray) -> np.ndarray:
    """Summed FIMs with lever arms ``p − shift`` re-expressed with lever arms ``p``: ``N⁻ᵀ F N⁻¹`` with
    ``N⁻¹ = [[I, −[shift]×], [0, I]]`` (the inverse of the change of origin in the module's docstring).

    fim     : (B, 6, 6) float64, summed about ``shift``; shift : (B, 3) or (3,) float64
    returns : (B, 6, 6) float64, symmetric
    """
    n_inv = _origin_change(shift, fim.shape[0], -1.0)
    out = np.einsum("bki,bkl,blj->bij", n_inv, fim, n_inv)
    return (out + out.transpose(0, 2, 1)) / 2.0


def _min_eig_about_origin(fim: np.ndarray, shift: np.ndarray) -> np.ndarray:
    """Smallest eigenvalue of :func:`shift_lever_arms` ``(fim, shift)`` for full-rank ``fim``, as the inverse of
    the largest eigenvalue of its inverse ``N F⁻¹ Nᵀ``: ``fim`` (summed about ``shift``) is well conditioned
    and inverts accurately, and a largest eigenvalue is accurate relative to itself, where the smallest of the
    ill-conditioned world FIM (a map 10 km from the origin) rounds to nothing. ``(B,) float64``."""
    n = _origin_change(shift, fim.shape[0], 1.0)
    inverse = np.einsum("bik,bkl,bjl->bij", n, np.linalg.inv(fim), n)
    return 1.0 / np.linalg.eigvalsh((inverse + inverse.transpose(0, 2, 1)) / 2.0)[:, -1]


def fim_metric(fim: np.ndarray, metric: str, centers: np.ndarray | None = None) -> np.ndarray:
    """Scalar metric of summed FIMs.

    fim     : (B, 6, 6) float64, symmetric
    centers : (B, 3) or (3,) float64: ``fim`` is summed about these points (lever arms ``X − C``) and the metric
              is wanted for lever arms ``X`` (the world perturbation); None: the metric of ``fim`` itself.
              ``logdet`` and the rank test do not depend on it; ``min_eig`` does
    returns : (B,) float64; rank-deficient sums give −inf (logdet) or 0 (min_eig)
    """
    if metric == "trace":
        if centers is not None:
            fim = shift_lever_arms(fim, centers)
        return np.trace(fim, axis1=1, axis2=2)
    eig = np.linalg.eigvalsh(fim) if fim.shape[0] else np.zeros((0, 6))
    top = np.maximum(eig[:, -1], 0.0)
    deficient = eig[:, 0] <= RANK_TOLERANCE * top
    if metric == "min_eig":
        smallest = eig[:, 0].copy()
        full = np.flatnonzero(~deficient)
        if centers is not None and full.size:
            centers = np.broadcast_to(centers, (fim.shape[0], 3))
            smallest[full] = _min_eig_about_origin(fim[full], centers[full])
        return np.where(deficient, 0.0, smallest)
    with np.errstate(divide="ignore", invalid="ignore"):
        logdet = np.sum(np.log(np.where(deficient[:, None], 1.0, eig)), axis=1)
    return np.where(deficient, -np.inf, logdet)
