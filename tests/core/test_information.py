"""Per-landmark Fisher information (paper §III.D, eq. 10–14) and the scalar metrics of its sums.

The expectations here are built independently of ``lidia_core.information``: a literal transcription of
eq. (13)–(14), central finite differences of the bearing under explicit SE(3) perturbations, and plain NumPy
(``det``, general ``eigvals``, per-pose loops).

Perturbation conventions, worked out for the tests below (``exp`` is the SE(3) exponential, ξ = (ρ, ω)):

- the paper's world-frame perturbation ``∂X^c/∂ξ^w = R_cw [−I₃ | [X]×]`` (eq. 11) is the *left* perturbation of
  the camera pose, ``T_wc ← exp(ξ)·T_wc``, i.e. ``T_cw ← T_cw·exp(−ξ)``:
  ``X^c(ξ) = R_cw (X − ρ − ω × X) + t_cw + O(ξ²) = X^c + R_cw(−ρ + [X]× ω)``;
- the camera (body) perturbation ``T_wc ← T_wc·exp(ξ)`` is ``T_cw ← exp(−ξ)·T_cw``, giving
  ``∂X^c/∂ξ = [−I₃ | [X^c]×] = R_cw [−I₃ | [X − C]×] blockdiag(R_cwᵀ, R_cwᵀ)``.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest
import trimesh
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from lidia_core import Camera, LandmarkMap, Scene, Sun, score
from lidia_core.geometry import camera_centers, look_at_T_cw
from lidia_core.information import fim_metric, pair_fim, pair_trace, sum_by_pose, summed_fim_by_pose

SIGMAS = (1.0, 0.01, 3e-3, 2.5)


# ----------------------------------------------------------------------------------------------------------------
# Independent helpers: skew matrices, SO(3)/SE(3) exponentials, random rigid poses
# ----------------------------------------------------------------------------------------------------------------
def skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rodrigues' formula."""
    theta = float(np.linalg.norm(w))
    if theta < 1e-15:
        return np.eye(3) + skew(w)
    K = skew(w / theta)
    return np.eye(3) + np.sin(theta) * K + (1.0 - np.cos(theta)) * K @ K


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """The SE(3) exponential of ξ = (ρ, ω): rotation exp(ω), translation V(ω)·ρ."""
    rho, w = xi[:3], xi[3:]
    theta = float(np.linalg.norm(w))
    K = skew(w)
    if theta < 1e-8:
        V = np.eye(3) + 0.5 * K
    else:
        V = np.eye(3) + (1.0 - np.cos(theta)) / theta**2 * K + (theta - np.sin(theta)) / theta**3 * K @ K
    T = np.eye(4)
    T[:3, :3] = so3_exp(w)
    T[:3, 3] = V @ rho
    return T


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    Q, Rr = np.linalg.qr(rng.normal(size=(3, 3)))
    Q = Q * np.sign(np.diag(Rr))
    if np.linalg.det(Q) < 0:
        Q[:, 0] = -Q[:, 0]
    return Q


def random_pose_T_cw(rng: np.random.Generator, center: np.ndarray) -> np.ndarray:
    """A random world-to-camera pose whose camera centre is ``center``."""
    R = random_rotation(rng)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ center
    return T


def random_pairs(rng: np.random.Generator, n: int, min_dist: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """``n`` (landmark, camera centre) pairs, at least ``min_dist`` apart, within a few metres of the origin."""
    X = rng.normal(scale=3.0, size=(n, 3))
    C = rng.normal(scale=3.0, size=(n, 3))
    close = np.linalg.norm(X - C, axis=1) < min_dist
    C[close] += 2.0 * min_dist
    return X, C


def paper_fim(T_cw: np.ndarray, X: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """Literal eq. (10)–(14): returns (FIM 6×6, J 3×6), columns translation then rotation."""
    R_cw, t_cw = T_cw[:3, :3], T_cw[:3, 3]
    Xc = R_cw @ X + t_cw  # (10)
    norm = np.linalg.norm(Xc)
    f = Xc / norm  # (10)
    dp_dxi = R_cw @ np.hstack([-np.eye(3), skew(X)])  # (11)
    df_dXc = (np.eye(3) - np.outer(f, f)) / norm  # (12)
    J = df_dXc @ dp_dxi  # (13)
    return J.T @ J / sigma**2, J  # (14)


def bearing(T_cw: np.ndarray, X: np.ndarray) -> np.ndarray:
    Xc = T_cw[:3, :3] @ X + T_cw[:3, 3]
    return Xc / np.linalg.norm(Xc)


def fd_jacobian(T_cw: np.ndarray, X: np.ndarray, perturbation: str, h: float = 1e-6) -> np.ndarray:
    """Central-difference Jacobian (3×6) of the bearing under the given SE(3) perturbation of the pose.

    "world"  : T_wc ← exp(ξ)·T_wc   ⇔  T_cw ← T_cw·exp(−ξ)
    "camera" : T_wc ← T_wc·exp(ξ)   ⇔  T_cw ← exp(−ξ)·T_cw
    """

    def perturbed(xi: np.ndarray) -> np.ndarray:
        T_wc = np.linalg.inv(T_cw)
        T_wc = se3_exp(xi) @ T_wc if perturbation == "world" else T_wc @ se3_exp(xi)
        return np.linalg.inv(T_wc)

    J = np.empty((3, 6))
    for k in range(6):
        e = np.zeros(6)
        e[k] = h
        J[:, k] = (bearing(perturbed(e), X) - bearing(perturbed(-e), X)) / (2.0 * h)
    return J


def blockdiag2(R: np.ndarray) -> np.ndarray:
    B = np.zeros((6, 6))
    B[:3, :3] = R
    B[3:, 3:] = R
    return B


# ----------------------------------------------------------------------------------------------------------------
# pair_fim against the paper's eq. (13)–(14)
# ----------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("sigma", SIGMAS)
def test_pair_fim_world_matches_literal_eq13_eq14_on_random_poses(sigma):
    rng = np.random.default_rng(1)
    X, C = random_pairs(rng, 40)
    T = [random_pose_T_cw(rng, c) for c in C]
    expected = np.stack([paper_fim(T[i], X[i], sigma)[0] for i in range(len(X))])
    got = pair_fim(X, C, sigma, "world")
    assert got.shape == (40, 6, 6)
    scale = np.abs(expected).max(axis=(1, 2), keepdims=True)
    np.testing.assert_allclose(got / scale, expected / scale, rtol=1e-9, atol=1e-12)


def test_pair_fim_world_with_one_center_broadcast_matches_literal_eq13_eq14():
    rng = np.random.default_rng(2)
    X, _ = random_pairs(rng, 15)
    c = np.array([0.3, -7.0, 1.2])
    T = random_pose_T_cw(rng, c)
    expected = np.stack([paper_fim(T, x, 0.02)[0] for x in X])
    got = pair_fim(X, c, 0.02, "world")
    scale = np.abs(expected).max(axis=(1, 2), keepdims=True)
    np.testing.assert_allclose(got / scale, expected / scale, rtol=1e-9, atol=1e-12)


def test_pair_fim_world_does_not_depend_on_camera_orientation():
    rng = np.random.default_rng(3)
    X = np.array([1.0, -2.0, 4.0])
    C = np.array([-1.5, 0.5, 0.2])
    fims = [paper_fim(random_pose_T_cw(rng, C), X, 0.1)[0] for _ in range(5)]
    got = pair_fim(X[None], C[None], 0.1, "world")[0]
    for F in fims:
        np.testing.assert_allclose(got, F, rtol=1e-9, atol=1e-12 * np.abs(F).max())


def test_pair_fim_is_zero_where_landmark_coincides_with_camera():
    X = np.array([[1.0, 2.0, 3.0], [0.0, 0.0, 5.0]])
    C = np.array([[1.0, 2.0, 3.0], [0.0, 0.0, 0.0]])
    for perturbation in ("world", "camera"):
        F = pair_fim(X, C, 0.1, perturbation)
        np.testing.assert_array_equal(F[0], np.zeros((6, 6)))
        assert np.abs(F[1]).max() > 0
        tr = pair_trace(X, C, 0.1, perturbation)
        assert tr[0] == 0.0 and tr[1] > 0


# ----------------------------------------------------------------------------------------------------------------
# Finite differences: the paper's world-frame perturbation
# ----------------------------------------------------------------------------------------------------------------
def test_left_perturbation_of_camera_pose_has_jacobian_of_eq13_by_central_differences():
    rng = np.random.default_rng(4)
    X, C = random_pairs(rng, 10)
    for i in range(len(X)):
        T = random_pose_T_cw(rng, C[i])
        J_fd = fd_jacobian(T, X[i], "world")
        J_paper = paper_fim(T, X[i], 1.0)[1]
        np.testing.assert_allclose(J_fd, J_paper, rtol=0, atol=1e-7 * np.abs(J_paper).max())


@pytest.mark.parametrize("sigma", (1.0, 0.01))
def test_pair_fim_world_matches_finite_difference_jacobian(sigma):
    rng = np.random.default_rng(5)
    X, C = random_pairs(rng, 10)
    for i in range(len(X)):
        T = random_pose_T_cw(rng, C[i])
        J_fd = fd_jacobian(T, X[i], "world")
        expected = J_fd.T @ J_fd / sigma**2
        got = pair_fim(X[i : i + 1], C[i : i + 1], sigma, "world")[0]
        np.testing.assert_allclose(got, expected, rtol=0, atol=1e-6 * np.abs(expected).max())


def test_left_perturbation_of_T_cw_is_not_the_papers_world_perturbation():
    # Guard on the convention itself: T_cw ← exp(ξ)·T_cw gives ∂X^c/∂ξ = [I | −[X^c]×], whose FIM differs.
    rng = np.random.default_rng(6)
    X = np.array([2.0, 1.0, 5.0])
    T = random_pose_T_cw(rng, np.array([0.5, -1.0, 0.0]))
    J_fd = np.empty((3, 6))
    for k in range(6):
        e = np.zeros(6)
        e[k] = 1e-6
        J_fd[:, k] = (bearing(se3_exp(e) @ T, X) - bearing(se3_exp(-e) @ T, X)) / 2e-6
    wrong = J_fd.T @ J_fd
    right = paper_fim(T, X, 1.0)[0]
    assert np.abs(wrong - right).max() > 1e-2 * np.abs(right).max()


# ----------------------------------------------------------------------------------------------------------------
# Finite differences: the camera (body-frame) perturbation
# ----------------------------------------------------------------------------------------------------------------
def _camera_case(rng: np.random.Generator, n_landmarks: int):
    C = rng.normal(scale=3.0, size=3)
    T = random_pose_T_cw(rng, C)
    R = T[:3, :3]
    # Landmarks in front of the camera, 1–8 m away.
    Xc = np.column_stack(
        [rng.uniform(-2, 2, n_landmarks), rng.uniform(-2, 2, n_landmarks), rng.uniform(1, 8, n_landmarks)]
    )
    X = (Xc - T[:3, 3]) @ R
    return T, C, X


@pytest.mark.parametrize("sigma", (1.0, 0.05))
def test_camera_perturbation_fim_is_similar_to_finite_difference_body_fim_single_landmarks(sigma):
    rng = np.random.default_rng(7)
    for _ in range(8):
        T, C, X = _camera_case(rng, 1)
        J_fd = fd_jacobian(T, X[0], "camera")
        F_fd = J_fd.T @ J_fd / sigma**2
        F = pair_fim(X, C[None], sigma, "camera")[0]
        top = np.abs(F_fd).max()
        np.testing.assert_allclose(np.trace(F), np.trace(F_fd), rtol=1e-6)
        np.testing.assert_allclose(np.linalg.eigvalsh(F), np.linalg.eigvalsh(F_fd), rtol=0, atol=1e-6 * top)
        # The similarity is blockdiag(R_cw, R_cw), as worked out in the module docstring.
        B = blockdiag2(T[:3, :3])
        np.testing.assert_allclose(B @ F @ B.T, F_fd, rtol=0, atol=1e-6 * top)


@pytest.mark.parametrize("n_landmarks", (3, 5, 12))
def test_camera_perturbation_summed_fim_has_finite_difference_trace_logdet_and_eigenvalues(n_landmarks):
    rng = np.random.default_rng(8 + n_landmarks)
    sigma = 0.01
    T, C, X = _camera_case(rng, n_landmarks)
    F_fd = sum(fd_jacobian(T, x, "camera").T @ fd_jacobian(T, x, "camera") for x in X) / sigma**2
    F = pair_fim(X, C, sigma, "camera").sum(axis=0)
    np.testing.assert_allclose(np.trace(F), np.trace(F_fd), rtol=1e-6)
    np.testing.assert_allclose(np.linalg.eigvalsh(F), np.linalg.eigvalsh(F_fd), rtol=1e-5)
    sign, logdet_fd = np.linalg.slogdet(F_fd)
    assert sign > 0
    np.testing.assert_allclose(fim_metric(F[None], "logdet")[0], logdet_fd, rtol=0, atol=1e-5)


def test_camera_fim_equals_world_fim_with_the_world_origin_moved_to_the_camera():
    rng = np.random.default_rng(9)
    X, C = random_pairs(rng, 25)
    X, C = X + 10.0, C + 10.0
    camera = pair_fim(X, C, 0.2, "camera")
    world_at_camera = pair_fim(X - C, np.zeros(3), 0.2, "world")
    np.testing.assert_allclose(camera, world_at_camera, rtol=1e-12, atol=1e-14 * np.abs(camera).max())
    world = pair_fim(X, C, 0.2, "world")
    assert np.all(np.abs(world - camera).max(axis=(1, 2)) > 1e-3 * np.abs(camera).max(axis=(1, 2)))


def test_world_fim_under_translation_by_a_is_congruent_by_the_lever_arm_shear():
    # A = [−I | [X + a]×] = [−I | [X]×]·M with M = [[I, −[a]×], [0, I]], so FIM' = Mᵀ FIM M (det M = 1).
    rng = np.random.default_rng(91)
    X, C = random_pairs(rng, 25)
    a = np.array([4.0, -7.0, 2.5])
    M = np.eye(6)
    M[:3, 3:] = -skew(a)
    before = pair_fim(X, C, 0.3, "world")
    after = pair_fim(X + a, C + a, 0.3, "world")
    expected = M.T @ before @ M
    np.testing.assert_allclose(after, expected, rtol=1e-10, atol=1e-12 * np.abs(expected).max())


# ----------------------------------------------------------------------------------------------------------------
# pair_trace
# ----------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("perturbation", ("world", "camera"))
@pytest.mark.parametrize("sigma", SIGMAS)
def test_pair_trace_equals_trace_of_pair_fim(perturbation, sigma):
    rng = np.random.default_rng(10)
    X, C = random_pairs(rng, 50)
    expected = np.trace(pair_fim(X, C, sigma, perturbation), axis1=1, axis2=2)
    np.testing.assert_allclose(pair_trace(X, C, sigma, perturbation), expected, rtol=1e-11)
    c = C[0]
    expected = np.trace(pair_fim(X, c, sigma, perturbation), axis1=1, axis2=2)
    np.testing.assert_allclose(pair_trace(X, c, sigma, perturbation), expected, rtol=1e-11)


@pytest.mark.parametrize("sigma", SIGMAS)
def test_pair_trace_camera_equals_two_over_d_squared_plus_two_over_sigma_squared(sigma):
    rng = np.random.default_rng(11)
    X, C = random_pairs(rng, 30)
    d = np.linalg.norm(X - C, axis=1)
    np.testing.assert_allclose(pair_trace(X, C, sigma, "camera"), (2.0 / d**2 + 2.0) / sigma**2, rtol=1e-12)


def test_pair_trace_world_equals_trace_of_literal_eq14():
    rng = np.random.default_rng(12)
    X, C = random_pairs(rng, 20)
    expected = [np.trace(paper_fim(random_pose_T_cw(rng, C[i]), X[i], 0.3)[0]) for i in range(20)]
    np.testing.assert_allclose(pair_trace(X, C, 0.3, "world"), expected, rtol=1e-10)


# ----------------------------------------------------------------------------------------------------------------
# Structure: symmetric PSD rank 2; sums full rank
# ----------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("perturbation", ("world", "camera"))
def test_every_pair_fim_is_symmetric_psd_of_rank_two(perturbation):
    rng = np.random.default_rng(13)
    X, C = random_pairs(rng, 200)
    F = pair_fim(X, C, 0.05, perturbation)
    np.testing.assert_allclose(F, np.swapaxes(F, 1, 2), rtol=0, atol=1e-14 * np.abs(F).max())
    eig = np.linalg.eigvalsh(F)
    top = eig[:, -1:]
    assert np.all(eig >= -1e-12 * top)
    assert np.all(eig[:, -2:] > 1e-8 * top)  # two non-zero eigenvalues
    assert np.all(np.abs(eig[:, :4]) <= 1e-12 * top)  # four zero eigenvalues


@pytest.mark.parametrize("perturbation", ("world", "camera"))
@pytest.mark.parametrize("n_landmarks", (3, 4, 20))
def test_sum_of_three_or_more_generic_landmarks_is_full_rank(perturbation, n_landmarks):
    rng = np.random.default_rng(14 + n_landmarks)
    c = rng.normal(size=3)
    X = c + rng.normal(scale=4.0, size=(n_landmarks, 3))
    F = pair_fim(X, c, 0.05, perturbation).sum(axis=0)
    eig = np.linalg.eigvalsh(F)
    assert eig[0] > 1e-8 * eig[-1]
    assert np.linalg.matrix_rank(F) == 6


@pytest.mark.parametrize("perturbation", ("world", "camera"))
def test_sum_of_two_landmarks_has_rank_four(perturbation):
    X = np.array([[1.0, 2.0, 5.0], [-3.0, 0.5, 4.0]])
    c = np.array([0.2, 0.1, -0.3])
    F = pair_fim(X, c, 1.0, perturbation).sum(axis=0)
    assert np.linalg.matrix_rank(F, tol=1e-10 * np.abs(F).max()) == 4


# ----------------------------------------------------------------------------------------------------------------
# fim_metric
# ----------------------------------------------------------------------------------------------------------------
def _random_full_rank_sums(rng: np.random.Generator, n_sums: int, perturbation: str) -> np.ndarray:
    out = []
    for _ in range(n_sums):
        c = rng.normal(size=3)
        X = c + rng.normal(scale=3.0, size=(int(rng.integers(3, 30)), 3))
        out.append(pair_fim(X, c, float(rng.uniform(0.01, 2.0)), perturbation).sum(axis=0))
    return np.stack(out)


@pytest.mark.parametrize("perturbation", ("world", "camera"))
def test_fim_metric_trace_is_matrix_trace(perturbation):
    F = _random_full_rank_sums(np.random.default_rng(20), 10, perturbation)
    np.testing.assert_allclose(fim_metric(F, "trace"), [np.sum(np.diag(f)) for f in F], rtol=1e-14)


@pytest.mark.parametrize("perturbation", ("world", "camera"))
def test_fim_metric_logdet_equals_log_of_determinant(perturbation):
    F = _random_full_rank_sums(np.random.default_rng(21), 10, perturbation)
    expected = np.log([np.linalg.det(f) for f in F])
    np.testing.assert_allclose(fim_metric(F, "logdet"), expected, rtol=1e-9, atol=1e-7)


@pytest.mark.parametrize("perturbation", ("world", "camera"))
def test_fim_metric_min_eig_equals_smallest_eigenvalue(perturbation):
    F = _random_full_rank_sums(np.random.default_rng(22), 10, perturbation)
    expected = [np.min(np.linalg.eigvals(f).real) for f in F]
    np.testing.assert_allclose(fim_metric(F, "min_eig"), expected, rtol=1e-6)


def test_fim_metric_on_generic_spd_matrices_matches_numpy():
    rng = np.random.default_rng(23)
    A = rng.normal(size=(7, 6, 6))
    F = A @ np.swapaxes(A, 1, 2) + 0.1 * np.eye(6)
    np.testing.assert_allclose(fim_metric(F, "logdet"), np.log(np.linalg.det(F)), rtol=1e-10)
    np.testing.assert_allclose(fim_metric(F, "min_eig"), np.linalg.eigvals(F).real.min(axis=1), rtol=1e-8)


@pytest.mark.parametrize("perturbation", ("world", "camera"))
def test_fim_metric_rank_deficient_sums_give_minus_inf_logdet_and_zero_min_eig(perturbation):
    c = np.array([0.5, -0.5, 1.0])
    X = np.array([[1.0, 2.0, 5.0], [-3.0, 0.5, 4.0], [2.0, -1.0, 6.0]])
    one = pair_fim(X[:1], c, 0.1, perturbation).sum(axis=0)
    two = pair_fim(X[:2], c, 0.1, perturbation).sum(axis=0)
    zero = np.zeros((6, 6))
    # Three landmarks on one line through the camera: rank 4 (bearings all parallel).
    collinear = pair_fim(c + np.outer([1.0, 2.5, 7.0], [0.3, -0.4, 0.866]), c, 0.1, perturbation).sum(axis=0)
    full = pair_fim(X, c, 0.1, perturbation).sum(axis=0)
    F = np.stack([one, two, zero, collinear, full])
    logdet = fim_metric(F, "logdet")
    min_eig = fim_metric(F, "min_eig")
    assert np.all(logdet[:4] == -np.inf)
    np.testing.assert_array_equal(min_eig[:4], 0.0)
    assert np.isfinite(logdet[4])
    np.testing.assert_allclose(logdet[4], np.log(np.linalg.det(full)), rtol=1e-9)
    assert min_eig[4] > 0
    np.testing.assert_allclose(fim_metric(F, "trace")[2], 0.0)


@pytest.mark.parametrize("metric", ("trace", "logdet", "min_eig"))
def test_fim_metric_on_empty_batch_has_shape_zero(metric):
    out = fim_metric(np.zeros((0, 6, 6)), metric)
    assert out.shape == (0,)


# ----------------------------------------------------------------------------------------------------------------
# sum_by_pose / summed_fim_by_pose
# ----------------------------------------------------------------------------------------------------------------
def _sorted_pose_idx(rng: np.random.Generator, n_pairs: int, n_poses: int, empty: tuple[int, ...]) -> np.ndarray:
    allowed = np.setdiff1d(np.arange(n_poses), empty)
    return np.sort(rng.choice(allowed, size=n_pairs))


def test_sum_by_pose_matches_plain_per_pose_sum_beyond_65536_pairs_with_empty_poses():
    rng = np.random.default_rng(30)
    n_poses = 12
    empty = (0, 4, 11)
    pose_idx = _sorted_pose_idx(rng, 150_001, n_poses, empty)
    values = rng.normal(size=(pose_idx.size, 3))
    got = sum_by_pose(values, pose_idx, n_poses)
    expected = np.stack([values[pose_idx == k].sum(axis=0) for k in range(n_poses)])
    assert got.shape == (n_poses, 3)
    np.testing.assert_allclose(got, expected, rtol=1e-10, atol=1e-9)
    np.testing.assert_array_equal(got[list(empty)], 0.0)


def test_sum_by_pose_with_one_pose_straddling_the_block_boundary():
    # Pose 1 owns pairs 60,000 … 70,000, across the 65,536 block edge; pose 2 has none; pose 3 the rest.
    pose_idx = np.concatenate([np.zeros(60_000, int), np.ones(10_001, int), np.full(5_000, 3)])
    values = np.arange(pose_idx.size, dtype=np.float64)
    got = sum_by_pose(values, pose_idx, 5)
    expected = [values[:60_000].sum(), values[60_000:70_001].sum(), 0.0, values[70_001:].sum(), 0.0]
    np.testing.assert_allclose(got, expected, rtol=1e-13)


def test_sum_by_pose_with_many_short_runs_and_pose_changes_at_the_block_edges():
    rng = np.random.default_rng(32)
    n_poses = 60_000
    counts = rng.integers(0, 4, size=n_poses)  # about a quarter of the poses have no pair
    counts[0] = 65_535  # pose 0 ends just before the first block edge; pose 1 holds pair 65,535 alone
    counts[1] = 1
    pose_idx = np.repeat(np.arange(n_poses), counts)
    values = rng.normal(size=(pose_idx.size, 2))
    expected = np.zeros((n_poses, 2))
    np.add.at(expected, pose_idx, values)
    got = sum_by_pose(values, pose_idx, n_poses)
    np.testing.assert_allclose(got, expected, rtol=1e-10, atol=1e-9)
    np.testing.assert_array_equal(got[counts == 0], 0.0)


def test_sum_by_pose_with_no_pairs_gives_zeros():
    got = sum_by_pose(np.zeros((0, 6, 6)), np.zeros(0, int), 4)
    np.testing.assert_array_equal(got, np.zeros((4, 6, 6)))


@pytest.mark.parametrize("perturbation", ("world", "camera"))
def test_summed_fim_by_pose_matches_per_pose_sum_of_pair_fim_beyond_65536_pairs(perturbation):
    rng = np.random.default_rng(31)
    n_poses = 7
    pose_idx = _sorted_pose_idx(rng, 70_000, n_poses, (2, 6))
    centers_by_pose = rng.normal(size=(n_poses, 3))
    C = centers_by_pose[pose_idx]
    X = C + rng.normal(scale=3.0, size=C.shape) + 0.3
    got = summed_fim_by_pose(X, C, pose_idx, n_poses, 0.02, perturbation)
    expected = np.zeros((n_poses, 6, 6))
    for k in range(n_poses):
        sel = pose_idx == k
        if sel.any():
            expected[k] = pair_fim(X[sel], C[sel], 0.02, perturbation).sum(axis=0)
    np.testing.assert_allclose(got, expected, rtol=1e-9, atol=1e-9 * np.abs(expected).max())
    np.testing.assert_array_equal(got[[2, 6]], 0.0)


# ----------------------------------------------------------------------------------------------------------------
# Invariances through lidia_core.score on a small scene
# ----------------------------------------------------------------------------------------------------------------
BOX_EXTENTS = np.array([2.0, 1.5, 1.0])
CAMERA = Camera(fx=400.0, fy=400.0, cx=320.0, cy=240.0, width=640, height=480)
POSITIONS = np.array([[5.0, 1.0, 2.0], [-4.0, 3.0, 1.5], [2.0, -5.0, 3.0], [1.0, 4.0, -3.0], [-3.0, -3.5, -2.0]])
TARGET = np.array([0.1, -0.2, 0.05])
SIGMA = 0.01


@functools.cache
def _box_scene() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Box vertices, faces, landmarks on its faces (kept off the edges) and look-at poses T_cw."""
    box = trimesh.creation.box(extents=BOX_EXTENTS)
    rng = np.random.default_rng(40)
    half = BOX_EXTENTS / 2
    pts = []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            p = rng.uniform(-0.9, 0.9, size=(40, 3)) * half
            p[:, axis] = sign * half[axis]
            pts.append(p)
    return np.asarray(box.vertices), np.asarray(box.faces), np.concatenate(pts), look_at_T_cw(POSITIONS, TARGET)


def _score_translated(a: np.ndarray, metric: str, perturbation: str):
    V, Fc, P, T = _box_scene()
    shift = np.eye(4)
    shift[:3, 3] = -a  # T_cw' = T_cw · Trans(−a): the same camera moved by a
    return score(
        LandmarkMap(P + a, sigma=SIGMA), Scene(V + a, Fc), CAMERA, T @ shift, metric=metric, perturbation=perturbation
    )


def test_box_scene_sees_some_but_not_all_landmarks_and_has_finite_logdet():
    r = _score_translated(np.zeros(3), "logdet", "world")
    assert np.all(r.n_geo >= 3) and np.all(r.n_geo < r.n_fov)
    assert np.all(r.n_fov == 240)
    assert np.all(np.isfinite(r.fif))


def test_box_scene_trace_matches_sum_of_camera_formula_over_visible_landmarks():
    r = _score_translated(np.zeros(3), "trace", "camera")
    V, Fc, P, T = _box_scene()
    # Visible = on a face whose outward side contains the camera.
    half = BOX_EXTENTS / 2
    for b, c in enumerate(POSITIONS):
        on_face = np.isclose(np.abs(P), half).argmax(axis=1)
        sign = np.sign(P[np.arange(len(P)), on_face])
        visible = sign * c[on_face] > half[on_face]
        d2 = np.sum((P[visible] - c) ** 2, axis=1)
        assert r.n_geo[b] == visible.sum()
        np.testing.assert_allclose(r.fif[b], np.sum(2.0 / d2 + 2.0) / SIGMA**2, rtol=1e-9)


translations = st.tuples(*[st.floats(-25.0, 25.0, allow_nan=False, allow_infinity=False)] * 3).map(np.array)


@settings(max_examples=20, deadline=None)
@given(a=translations)
def test_logdet_is_unchanged_when_scene_map_and_poses_are_translated_together(a):
    for perturbation in ("world", "camera"):
        base = _score_translated(np.zeros(3), "logdet", perturbation)
        moved = _score_translated(a, "logdet", perturbation)
        np.testing.assert_array_equal(moved.n_geo, base.n_geo)
        assert np.all(np.isfinite(base.fif))
        np.testing.assert_allclose(moved.fif, base.fif, rtol=0, atol=1e-6)


@settings(max_examples=20, deadline=None)
@given(a=translations)
def test_camera_trace_is_unchanged_and_world_trace_grows_under_a_common_translation(a):
    base_cam = _score_translated(np.zeros(3), "trace", "camera")
    moved_cam = _score_translated(a, "trace", "camera")
    np.testing.assert_array_equal(moved_cam.n_geo, base_cam.n_geo)
    np.testing.assert_allclose(moved_cam.fif, base_cam.fif, rtol=1e-9)
    # World trace per landmark is (2 + ‖X‖² + (X·u)²)/(σd²); shifting X by a changes the sum by aᵀQa + 2bᵀa with
    # Q ⪰ Σ I/(σd)² and ‖b‖ ≤ 2 max‖X‖ Σ 1/(σd)², so it strictly grows once ‖a‖ > 4 max‖X‖ (≈ 5.4 m here).
    assume(np.linalg.norm(a) > 6.0)
    base_w = _score_translated(np.zeros(3), "trace", "world")
    moved_w = _score_translated(a, "trace", "world")
    assert np.all(moved_w.fif > base_w.fif * (1 + 1e-6))


def test_world_trace_changes_and_camera_trace_does_not_for_a_fixed_translation():
    a = np.array([3.0, -1.0, 2.0])
    world = [_score_translated(v, "trace", "world").fif for v in (np.zeros(3), a)]
    camera = [_score_translated(v, "trace", "camera").fif for v in (np.zeros(3), a)]
    assert np.all(np.abs(world[1] - world[0]) > 1e-3 * world[0])
    np.testing.assert_allclose(camera[1], camera[0], rtol=1e-9)


@pytest.mark.parametrize("offset", [1e3, 1e4, 5e6])
def test_logdet_holds_far_from_the_world_origin(offset):
    # A map in a UTM-like frame (5e6 m is a northing): summed about the origin, the world FIM has entries of
    # order ‖X‖² beside ones of order 1 and its log-determinant was lost (−inf from 1 km). It is origin-invariant.
    a = np.array([offset, -0.5 * offset, 0.1 * offset])
    for perturbation in ("world", "camera"):
        base = _score_translated(np.zeros(3), "logdet", perturbation)
        moved = _score_translated(a, "logdet", perturbation)
        np.testing.assert_array_equal(moved.n_geo, base.n_geo)
        np.testing.assert_allclose(moved.fif, base.fif, rtol=0, atol=1e-6)


def test_min_eig_of_the_world_perturbation_is_that_of_the_summed_world_fims():
    # min_eig does depend on the origin under the world perturbation: compare with the literal sum of eq. (14)
    # FIMs (lever arm X) over the visible set, 30 m from the origin (well conditioned enough for float64).
    a = np.array([30.0, -20.0, 10.0])
    V, Fc, P, T = _box_scene()
    r = _score_translated(a, "min_eig", "world")
    visible = _score_translated(a, "trace", "camera")
    np.testing.assert_array_equal(r.n_geo, visible.n_geo)
    shift = np.eye(4)
    shift[:3, 3] = -a
    lm = LandmarkMap(P + a, sigma=SIGMA)
    ids = score(lm, Scene(V + a, Fc), CAMERA, T @ shift, [Sun((0.0, 0.0, -1.0))], include_landmark_ids=True,
                light_masks=lambda light: np.ones(len(lm), bool)).lidia_ids  # fmt: skip
    centers = camera_centers(T @ shift)
    for b in range(T.shape[0]):
        X = lm.points[ids[b]]
        F = sum(paper_fim(T[b] @ shift, x, SIGMA)[0] for x in X)
        expected = np.linalg.eigvalsh(F)[0]
        assert np.linalg.norm(centers[b]) > 30.0
        np.testing.assert_allclose(r.fif[b], expected, rtol=1e-6)


@pytest.mark.parametrize("r", [0.0, 30.0, 1e4, 1e5, 5e6])
def test_world_min_eig_far_from_the_origin_matches_its_closed_form(r):
    # Six landmarks at C ± d·e_i: summed about C the FIM is diag(a I, b I), a = 4/(σ²d²), b = 4/σ². About an
    # origin at distance r from C it is [[aI, −aS], [aS, bI − aS²]] with S = [C]×: eigenvalues a and b along C,
    # and, twice each across it, the roots of λ² − (a(1 + r²) + b)λ + ab, the smaller 2ab/(s + √(s² − 4ab)).
    sigma, d = 0.5, 3.0
    C = r * np.array([0.6, -0.8, 0.0]) if r else np.zeros(3)
    X = C + d * np.concatenate([np.eye(3), -np.eye(3)])
    a, b = 4.0 / (sigma * d) ** 2, 4.0 / sigma**2
    s = a * (1.0 + r * r) + b
    expected = min(a, b, 2.0 * a * b / (s + np.sqrt(s * s - 4.0 * a * b)))
    F_about_C = pair_fim(X, C, sigma, "camera").sum(axis=0)[None]
    np.testing.assert_allclose(F_about_C[0], np.diag([a, a, a, b, b, b]), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(fim_metric(F_about_C, "min_eig", C), [expected], rtol=1e-9)
    # logdet does not see the origin at all: log(a³b³)
    np.testing.assert_allclose(fim_metric(F_about_C, "logdet", C), [3 * np.log(a * b)], rtol=1e-12)
