"""Perception-aware path planning with RRT* (paper §VI.C, eq. 31).

Frames and units: world frame, metres, radians.

Cost of a path of poses Λ = (T⁽⁰⁾ … T⁽ᴷ⁾), eq. (31)::

    J(Λ) = length(Λ) / (ε + Σ_k Q(T⁽ᵏ⁾))

with the length the sum of the edges' lengths (arcs on the sphere, straight segments in the box) and Q the
quality of each pose of the path (its nodes) under the chosen model (``"lidia"``, ``"fif"`` or ``"graded"``). J is a ratio,
not a sum over edges, so each node keeps the length and the quality sum of its path from the start; a new node
picks the parent that gives it the lowest J, and rewiring moves a neighbour under the new node when that lowers
the neighbour's J (its subtree follows). The best path to the goal found so far is kept, so with a fixed seed,
more iterations never give a higher cost (the samples of a longer run begin with those of a shorter one).

- :func:`plan_on_sphere`: the paper's planner. The camera moves on a sphere and points at its centre; geodesic
  steering by at most ``step`` radians; rewiring radius ``min(step·3, γ·sqrt(log n / n))``.
- :func:`plan_in_box`: RRT* in a 3D box with collision checks against the mesh (the segment and four parallel
  segments at the robot's radius, and six rays of that length at each node), each node's orientation either
  pointing at a target or the node's best view; optionally a floor on the quality of every pose on the path,
  edges sampled every ``floor_spacing`` metres and evaluated in one batch.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from lidia_core.culling import check_visibility
from lidia_core.errors import InvalidInput
from lidia_core.geometry import Camera, as_finite_array, look_at_T_cw
from lidia_core.information import check_perturbation
from lidia_core.landmarks import LandmarkMap
from lidia_core.lightmasks import MaskProvider
from lidia_core.lights import Light, check_lighting, check_lights, illumination_cache_key, illumination_mask
from lidia_core.quality import score
from lidia_core.raycast import Scene

MODELS = ("lidia", "fif", "graded")

#: Share of RRT* samples that are the goal itself.
GOAL_BIAS = 0.05


@dataclass(frozen=True, eq=False)
class PlanResult:
    """The planned path: ``T_cw (K+1, 4, 4)``, ``positions (K+1, 3)``, ``qualities (K+1,)``; its cost (eq. 31),
    length; the tree's size, the iterations run and the seconds taken. ``found`` is False when no path reached
    the goal (then the arrays are empty, the cost is inf and ``reason`` says why)."""

    found: bool
    T_cw: np.ndarray
    positions: np.ndarray
    qualities: np.ndarray
    cost: float
    length: float
    tree_size: int
    iterations: int
    seconds: float
    model: str
    epsilon: float
    history: list[tuple[int, float]] = field(default_factory=list)
    reason: str | None = None


def path_cost(lengths: np.ndarray, qualities: np.ndarray, epsilon: float) -> float:
    """Eq. (31): Σ edge lengths / (ε + Σ node qualities)."""
    return float(np.sum(lengths)) / (epsilon + float(np.sum(qualities)))


def _check_model(model: str) -> str:
    if model not in MODELS:
        raise InvalidInput("model", f"must be 'lidia', 'fif' or 'graded', got {model!r}")
    return model


def _check_iterations(iterations) -> int:
    if (
        isinstance(iterations, bool)
        or not isinstance(iterations, (int, np.integer))
        or not 1 <= iterations <= 1_000_000
    ):
        raise InvalidInput("iterations", f"must be an integer in [1, 1e6], got {iterations!r}")
    return int(iterations)


class _Quality:
    """Quality of poses under one model, with the world-fixed lights' masks computed once."""

    def __init__(self, landmarks, scene, camera, lights, model, metric, normals=None, perturbation="camera",
                 lighting="side", visibility="exact", light_masks=None):  # fmt: skip
        self.args = (landmarks, scene, camera)
        self.visibility = check_visibility(visibility)
        self.lights = check_lights(lights)
        self.model = _check_model(model)
        self.metric = metric
        self.perturbation = check_perturbation(perturbation)
        self.lighting = check_lighting(lighting)
        if self.model == "graded" and normals is None:
            raise InvalidInput("model", "the graded model needs the landmarks' normals (a map ingested with a mesh)")
        # The side-aware rule needs the normals whatever the model; the graded model needs them to exist.
        self.normals = normals if (self.model == "graded" or self.lighting == "side") and scene is not None else None
        if light_masks is None:  # each world-fixed light's mask cast once for the whole plan
            masks = {illumination_cache_key(landmarks, scene, li): illumination_mask(landmarks, scene, li)
                     for li in self.lights if li.frame == "world"}  # fmt: skip
            light_masks = lambda light: masks[illumination_cache_key(landmarks, scene, light)]  # noqa: E731
        self.masks = light_masks
        self.calls = 0

    def __call__(self, T_cw: np.ndarray) -> np.ndarray:
        self.calls += 1
        r = score(*self.args, T_cw, self.lights, metric=self.metric, light_masks=self.masks, normals=self.normals,
                  perturbation=self.perturbation, lighting=self.lighting, visibility=self.visibility)  # fmt: skip
        q = {"lidia": r.lidia, "fif": r.fif, "graded": r.graded}[self.model]
        return np.where(np.isfinite(q), q, 0.0)


class _Tree:
    """Nodes with their parent, path length and path quality sum from the root."""

    def __init__(self, capacity: int, dim: int):
        self.states = np.zeros((capacity, dim))
        self.parent = np.full(capacity, -1, dtype=np.int64)
        self.length = np.zeros(capacity)
        self.qsum = np.zeros(capacity)
        self.quality = np.zeros(capacity)
        self.edge = np.zeros(capacity)
        self.children: list[list[int]] = [[] for _ in range(capacity)]
        self.n = 0

    def add(self, state, parent: int, edge: float, quality: float) -> int:
        i = self.n
        self.states[i] = state
        self.parent[i] = parent
        self.edge[i] = edge
        self.quality[i] = quality
        self.length[i] = (self.length[parent] if parent >= 0 else 0.0) + edge
        self.qsum[i] = (self.qsum[parent] if parent >= 0 else 0.0) + quality
        if parent >= 0:
            self.children[parent].append(i)
        self.n += 1
        return i

    def reparent(self, i: int, parent: int, edge: float) -> None:
        self.children[self.parent[i]].remove(i)
        self.parent[i] = parent
        self.edge[i] = edge
        self.children[parent].append(i)
        stack = [i]
        while stack:  # propagate the new length and quality sum down the subtree
            k = stack.pop()
            p = self.parent[k]
            self.length[k] = self.length[p] + self.edge[k]
            self.qsum[k] = self.qsum[p] + self.quality[k]
            stack.extend(self.children[k])

    def path(self, i: int) -> list[int]:
        out = []
        while i >= 0:
            out.append(i)
            i = int(self.parent[i])
        return out[::-1]


def _rrt_star(
    start, goal, sample: Callable[[], np.ndarray], distance: Callable[[np.ndarray, np.ndarray], np.ndarray],
    steer: Callable[[np.ndarray, np.ndarray], np.ndarray], edge_ok: Callable[[np.ndarray, np.ndarray], bool],
    quality: Callable[[np.ndarray], float], iterations: int, step: float, gamma: float, epsilon: float,
    dim: int, goal_tolerance: float, bias_seed: int = 0, stop: Callable[[], None] | None = None,
):  # fmt: skip
    """Generic RRT* with the ratio cost of eq. (31); returns (tree, best goal node or -1, history)."""
    rng_bias = np.random.default_rng(bias_seed)
    tree = _Tree(2 * iterations + 2, dim)
    tree.add(start, -1, 0.0, quality(start))
    best, best_cost, history, goals = None, np.inf, [], []

    def snapshot(g: int):
        idx = tree.path(g)
        return tree.states[idx].copy(), tree.quality[idx].copy(), tree.edge[idx[1:]].copy()

    def J(length, qsum):
        return length / (epsilon + qsum)

    for it in range(1, iterations + 1):
        if stop is not None:  # raises to end the work (a deadline, a client that went away)
            stop()
        # Goal bias: one sample in twenty is the goal itself (drawn from the same stream, so the models share it).
        x_rand = goal if rng_bias.random() < GOAL_BIAS else sample()
        d_all = distance(tree.states[: tree.n], x_rand)
        nearest = int(np.argmin(d_all))
        x_new = steer(tree.states[nearest], x_rand)
        if not edge_ok(tree.states[nearest], x_new):
            continue
        q_new = quality(x_new)
        d_new = distance(tree.states[: tree.n], x_new)
        radius = min(3.0 * step, gamma * np.sqrt(np.log(tree.n + 1) / (tree.n + 1)))
        near = np.flatnonzero(d_new <= max(radius, step))
        # Choose the parent giving the lowest J.
        best_parent, best_j, best_edge = (
            nearest,
            J(tree.length[nearest] + d_new[nearest], tree.qsum[nearest] + q_new),
            d_new[nearest],
        )
        for k in near:
            if k == nearest:
                continue
            j = J(tree.length[k] + d_new[k], tree.qsum[k] + q_new)
            if j < best_j and edge_ok(tree.states[k], x_new):
                best_parent, best_j, best_edge = int(k), j, d_new[k]
        i = tree.add(x_new, best_parent, float(best_edge), float(q_new))
        # Rewire the neighbours through the new node when that lowers their J.
        for k in near:
            if k == best_parent or k == i:
                continue
            j_via = J(tree.length[i] + d_new[k], tree.qsum[i] + tree.quality[k])
            if (
                j_via < J(tree.length[k], tree.qsum[k])
                and _not_ancestor(tree, int(k), i)
                and edge_ok(x_new, tree.states[k])
            ):
                tree.reparent(int(k), i, float(d_new[k]))
        # Try to reach the goal from the new node.
        d_goal = float(distance(x_new[None], goal)[0])
        if d_goal <= goal_tolerance and edge_ok(x_new, goal):
            if not goals:
                goal_quality = quality(goal)
            goals.append(tree.add(goal, i, d_goal, goal_quality))
        if goals:
            # Rewiring may have lowered (or raised) the cost of a goal node's path: keep the best seen.
            g_idx = np.array(goals)
            costs = tree.length[g_idx] / (epsilon + tree.qsum[g_idx])
            k = int(np.argmin(costs))
            if costs[k] < best_cost:
                best, best_cost = snapshot(int(g_idx[k])), float(costs[k])
                history.append((it, best_cost))
    return tree, best, best_cost, history


def _not_ancestor(tree: _Tree, k: int, i: int) -> bool:
    """True when node k is not on the path from the root to i (so i may become k's parent)."""
    while i >= 0:
        if i == k:
            return False
        i = int(tree.parent[i])
    return True


# ----------------------------------------------------------------------------------------------------------------
# The paper's planner: on a sphere, pointing at its centre
# ----------------------------------------------------------------------------------------------------------------
def _slerp(a: np.ndarray, b: np.ndarray, t: float) -> np.ndarray:
    omega = float(np.arccos(np.clip(a @ b, -1.0, 1.0)))
    if omega < 1e-12:
        return a.copy()
    return (np.sin((1 - t) * omega) * a + np.sin(t * omega) * b) / np.sin(omega)


def plan_on_sphere(
    landmarks: LandmarkMap, scene: Scene | None, camera: Camera, lights: list[Light], center, radius: float,
    start, goal, *, model: str = "lidia", metric: str = "trace", iterations: int = 500, step: float = 0.15,
    epsilon: float = 1e-3, seed: int = 0, normals=None, perturbation: str = "camera", lighting: str = "side",
    visibility: str = "exact", light_masks: MaskProvider | None = None, stop: Callable[[], None] | None = None,
) -> PlanResult:  # fmt: skip
    """RRT* over camera positions on the sphere (``center (3,)``, ``radius`` m), each pose looking at the centre.

    start, goal : (3,) positions (projected onto the sphere) or directions from the centre
    step        : largest geodesic step, radians; goal reached within one step
    normals     : (L, 3) float64 landmark normals: needed by ``model="graded"`` and by the side-aware lighting
    perturbation, lighting : as :func:`lidia_core.score` (defaults "camera" and "side"; without normals the
                  paper's lighting rule applies)
    light_masks : the world-fixed lights' masks (a server's cache), as for :func:`lidia_core.score`; by default
                  each is cast once for the whole plan
    stop        : called before each iteration; it raises to end the work early
    """
    t0 = time.perf_counter()
    center = as_finite_array(center, "center", (3,))
    if not (isinstance(radius, (int, float)) and np.isfinite(radius) and radius > 0):
        raise InvalidInput("radius", f"must be a positive number of metres, got {radius!r}")
    iterations = _check_iterations(iterations)
    if not (isinstance(step, (int, float)) and 0 < step <= np.pi):
        raise InvalidInput("step", f"must lie in (0, π] radians, got {step!r}")
    s = _on_sphere(start, center, "start")
    g = _on_sphere(goal, center, "goal")
    _refuse_inside(scene, {"start": center + radius * s, "goal": center + radius * g})
    q = _Quality(landmarks, scene, camera, lights, model, metric, normals, perturbation, lighting, visibility,
                 light_masks)
    rng = np.random.default_rng(seed)

    def poses(states):
        return look_at_T_cw(center + radius * np.atleast_2d(states), center)

    def sample():
        v = rng.normal(size=3)
        return v / np.linalg.norm(v)

    def distance(states, x):
        return radius * np.arccos(np.clip(np.atleast_2d(states) @ x, -1.0, 1.0))

    def steer(a, b):
        omega = float(np.arccos(np.clip(a @ b, -1.0, 1.0)))
        return b if omega <= step else _slerp(a, b, step / omega)

    tree, best, _, history = _rrt_star(
        s, g, sample, distance, steer, lambda a, b: True, lambda x: float(q(poses(x))[0]), iterations,
        radius * step, radius * 2.0 * np.sqrt(2.0) * 1.5, epsilon, 3, radius * step, seed + 1, stop,
    )  # fmt: skip
    return _result(tree, best, history, poses, lambda states: center + radius * states, iterations, t0, model, epsilon)


def _refuse_inside(scene: Scene | None, points: dict) -> None:
    """InvalidInput naming the first of ``points`` (name → (3,) position) inside a closed part of the mesh."""
    if scene is None:
        return
    inside = scene.inside_closed(np.array(list(points.values())))
    for name, flag in zip(points, inside):
        if flag:
            raise InvalidInput(name, "lies inside a closed part of the mesh: no path can leave it")


def _on_sphere(value, center, field_name) -> np.ndarray:
    v = as_finite_array(value, field_name, (3,)) - center
    n = np.linalg.norm(v)
    if n < 1e-12:
        raise InvalidInput(field_name, "must differ from the sphere's centre")
    return v / n


def _result(tree, best, history, poses_of, positions_of, iterations, t0, model, epsilon, blocked=None) -> PlanResult:
    """The recorded best path: ``best`` = (states, qualities, edge lengths) or None; ``blocked`` counts the steps
    refused, by cause (for the reason given when no path was found)."""
    if best is None:
        empty = np.zeros((0,))
        refused = ", ".join(f"{n} steps refused by {cause}" for cause, n in (blocked or {}).items() if n)
        reason = (f"no branch of the tree came within one step of the goal in {iterations} iterations "
                  f"({tree.n} nodes{'; ' + refused if refused else ''}); more iterations, a larger step or a "
                  f"lower quality floor may find one")  # fmt: skip
        return PlanResult(False, np.zeros((0, 4, 4)), np.zeros((0, 3)), empty, float("inf"), float("inf"), tree.n,
                          iterations, time.perf_counter() - t0, model, epsilon, history, reason)  # fmt: skip
    states, qualities, lengths = best
    return PlanResult(True, poses_of(states), positions_of(states), qualities, path_cost(lengths, qualities, epsilon),
                      float(lengths.sum()), tree.n, iterations, time.perf_counter() - t0, model, epsilon, history)  # fmt: skip


# ----------------------------------------------------------------------------------------------------------------
# The general variant: a 3D box with collisions
# ----------------------------------------------------------------------------------------------------------------
def plan_in_box(
    landmarks: LandmarkMap, scene: Scene | None, camera: Camera, lights: list[Light], box_min, box_max, start, goal,
    *, model: str = "lidia", metric: str = "trace", orientation: str = "target", target=None, n_directions: int = 200,
    robot_radius: float = 0.0, quality_floor: float | None = None, floor_spacing: float | None = None,
    iterations: int = 500, step: float = 1.0, epsilon: float = 1e-3, seed: int = 0, normals=None,
    perturbation: str = "camera", lighting: str = "side", visibility: str = "exact",
    light_masks: MaskProvider | None = None, stop: Callable[[], None] | None = None,
) -> PlanResult:  # fmt: skip
    """RRT* over positions in the box ``[box_min, box_max]`` avoiding the mesh.

    orientation   : "target" (every pose looks at ``target``) or "best_view" (each node takes its best view under
                    ``model``; the edges' intermediate poses look along the direction of their nearer node)
    quality_floor : if given, every pose on the path (nodes, and samples along edges every ``floor_spacing`` m,
                    default step / 4) must have at least this quality
    light_masks   : the world-fixed lights' masks, as for :func:`plan_on_sphere`
    stop          : called before each iteration; it raises to end the work early
    """
    from lidia_core.viewpoint import best_view

    t0 = time.perf_counter()
    lo = as_finite_array(box_min, "box_min", (3,))
    hi = as_finite_array(box_max, "box_max", (3,))
    if np.any(hi <= lo):
        raise InvalidInput("box_max", "must exceed box_min on every axis")
    s = as_finite_array(start, "start", (3,))
    g = as_finite_array(goal, "goal", (3,))
    for name, p in (("start", s), ("goal", g)):
        if np.any(p < lo) or np.any(p > hi):
            raise InvalidInput(name, "lies outside the box")
    if orientation not in ("target", "best_view"):
        raise InvalidInput("orientation", f"must be 'target' or 'best_view', got {orientation!r}")
    if orientation == "target":
        target = as_finite_array(target if target is not None else (lo + hi) / 2, "target", (3,))
    if not (isinstance(robot_radius, (int, float)) and np.isfinite(robot_radius) and robot_radius >= 0):
        raise InvalidInput("robot_radius", f"must be a non-negative number of metres, got {robot_radius!r}")
    iterations = _check_iterations(iterations)
    if not (isinstance(step, (int, float)) and np.isfinite(step) and step > 0):
        raise InvalidInput("step", f"must be a positive number of metres, got {step!r}")
    q = _Quality(landmarks, scene, camera, lights, model, metric, normals, perturbation, lighting, visibility,
                 light_masks)
    rng = np.random.default_rng(seed)
    spacing = floor_spacing or step / 4.0
    views: dict[bytes, np.ndarray] = {}

    def pose_at(p: np.ndarray) -> np.ndarray:
        if orientation == "target":
            return look_at_T_cw(p[None], target)[0]
        key = p.tobytes()
        if key not in views:
            v = best_view(landmarks, scene, camera, p, q.lights, n_directions=n_directions, metric=metric,
                          light_masks=q.masks, normals=q.normals, perturbation=q.perturbation,
                          lighting=q.lighting, visibility=q.visibility)  # fmt: skip
            views[key] = v.best[model].T_cw
        return views[key]

    def free_point(p: np.ndarray) -> bool:
        if scene is None or robot_radius == 0:
            return True
        dirs = np.vstack([np.eye(3), -np.eye(3)])
        return not scene.occluded_segments(np.broadcast_to(p, (6, 3)), p + robot_radius * dirs).any()

    blocked = {"the mesh": 0, "the quality floor": 0}

    def edge_ok(a: np.ndarray, b: np.ndarray) -> bool:
        if scene is not None:
            d = b - a
            n = np.linalg.norm(d)
            offsets = [np.zeros(3)]
            if robot_radius > 0 and n > 0:
                u = d / n
                e1 = np.cross(u, [1.0, 0.0, 0.0] if abs(u[0]) < 0.9 else [0.0, 1.0, 0.0])
                e1 /= np.linalg.norm(e1)
                e2 = np.cross(u, e1)
                offsets += [robot_radius * e1, -robot_radius * e1, robot_radius * e2, -robot_radius * e2]
            starts = np.array([a + o for o in offsets])
            if scene.occluded_segments(starts, starts + d).any() or not free_point(b):
                blocked["the mesh"] += 1
                return False
        if quality_floor is not None:
            n_samples = max(1, int(np.ceil(np.linalg.norm(b - a) / spacing)))
            ts = np.linspace(0.0, 1.0, n_samples + 1)[1:]
            pts = a + ts[:, None] * (b - a)
            if orientation == "target":
                T = look_at_T_cw(pts, target)
            else:
                Ta, Tb = pose_at(a), pose_at(b)
                T = np.array([Tb if t > 0.5 else Ta for t in ts])
                T[:, :3, 3] = -np.einsum("bij,bj->bi", T[:, :3, :3], pts)
            if np.any(q(T) < quality_floor):  # the edge's poses, in one batch
                blocked["the quality floor"] += 1
                return False
        return True

    def sample():
        return lo + rng.random(3) * (hi - lo)

    def distance(states, x):
        return np.linalg.norm(np.atleast_2d(states) - x, axis=1)

    def steer(a, b):
        d = b - a
        n = np.linalg.norm(d)
        return b if n <= step else a + d * (step / n)

    _refuse_inside(scene, {"start": s, "goal": g})
    if not free_point(s) or not free_point(g):
        raise InvalidInput("start" if not free_point(s) else "goal", "is within the robot's radius of the mesh")
    if quality_floor is not None:
        for name, p in (("start", s), ("goal", g)):
            if q(pose_at(p)[None])[0] < quality_floor:
                raise InvalidInput(name, "its quality is below the quality floor")
    gamma = 2.0 * np.linalg.norm(hi - lo)
    tree, best, _, history = _rrt_star(
        s, g, sample, distance, steer, edge_ok, lambda x: float(q(pose_at(x)[None])[0]), iterations, step, gamma,
        epsilon, 3, step, seed + 1, stop,
    )  # fmt: skip
    return _result(tree, best, history, lambda states: np.array([pose_at(p) for p in states]), lambda states: states.copy(),
                   iterations, t0, model, epsilon, blocked)  # fmt: skip
