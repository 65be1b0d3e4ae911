"""The paper's study (§VI.B): prediction fidelity (Fig. 5–6) and view selection (Table I), LIDIA against FIF.

Frames and units: world frame, metres, degrees only in reported angles. Everything is seeded: the same
configuration gives the same numbers.

- *Database range*: cameras at about the database's distance, looking near the object's centre; references are
  the database images nearest in viewpoint.
- *Closer range*: cameras a few metres off the surface, looking at it; references are rendered nearby under the
  query's light and tied to landmarks through the rendered depth.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from lidia_core.evaluation.localize import (
    LocalizeParams,
    database_references,
    localize,
    nearby_references,
    quality_of,
)
from lidia_core.evaluation.mapping import FeatureMap, MapBuildParams, build_feature_map
from lidia_core.evaluation.render import RenderParams, render
from lidia_core.fov import fov_mask
from lidia_core.geometry import Camera, look_at_T_cw
from lidia_core.lights import Sun
from lidia_core.quality import score
from lidia_core.raycast import Scene
from lidia_core.viewpoint import best_view

#: Table I's thresholds: (metres, degrees).
THRESHOLDS = ((0.05, 0.4), (0.25, 2.0), (0.5, 3.0), (1.0, 5.0))
PAPER_TABLE_I = {
    "database": {"FIF": [5.7, 23.9, 32.9, 39.8], "LIDIA": [14.4, 41.5, 49.4, 52.8]},
    "closer": {"FIF": [4.5, 11.4, 18.2, 40.9], "LIDIA": [20.5, 43.2, 70.5, 90.5]},
}
RANGES = ("database", "closer")
#: The predictors compared in both experiments.
FIDELITY_PREDICTORS = ("lidia", "fif", "graded")
VIEW_PREDICTORS = FIDELITY_PREDICTORS

#: Sun directions (the way the light travels); some leave much of the object dark from many viewpoints.
DEFAULT_SUNS = {
    "from +x": (-1.0, 0.0, 0.0),
    "from -y": (0.0, 1.0, 0.0),
    "from +z": (0.0, 0.0, -1.0),
    "from -z, low": (0.3, 0.2, 1.0),
    "from -x, oblique": (0.8, -0.4, -0.45),
}


@dataclass(frozen=True)
class EvalConfig:
    """What one run measures. ``quick`` shrinks every count to a smoke run of every stage (seconds, not minutes)."""

    quick: bool = False
    seed: int = 0
    suns: dict = field(default_factory=lambda: dict(DEFAULT_SUNS))
    n_db_images: int = 40
    n_fidelity: int = 10
    n_view_positions: int = 8
    n_directions: int = 300
    #: The paper's world-frame perturbation (eq. 14 as written), which the product's default ("camera") replaces;
    #: the actual qualities (eq. 15) are computed with it as well, so predictions and outcomes share one measure.
    perturbation: str = "world"
    #: The lighting rule of the predictions: the side-aware default (the demo's bodies are closed: it changes only
    #: landmarks the sun grazes)
    lighting: str = "side"
    #: The images' resolution relative to the scene's camera (:meth:`~lidia_core.geometry.Camera.scaled`): the
    #: quick run renders and searches a quarter of the pixels
    image_scale: float = 1.0

    @classmethod
    def make(cls, quick: bool = False, seed: int = 0) -> EvalConfig:
        if quick:
            # A smoke run of every stage and output (about 10 s on 2 cores): two suns, a few poses per range,
            # images at half the resolution.
            suns = {k: DEFAULT_SUNS[k] for k in ("from +x", "from -z, low")}
            return cls(quick=True, seed=seed, suns=suns, n_db_images=12, n_fidelity=3, n_view_positions=1,
                       n_directions=100, image_scale=0.5)  # fmt: skip
        return cls(quick=False, seed=seed)


@dataclass(frozen=True, eq=False)
class EvalScene:
    name: str
    scene: Scene
    mesh: object
    camera: Camera
    center: np.ndarray
    database_radius: float
    closer_distance: tuple[float, float]


def make_scene(name: str, mesh, camera: Camera) -> EvalScene:
    """An evaluation scene around a mesh: the database at 0.9 × its diagonal, closer range 0.2–0.35 × of it."""
    scene = Scene.from_trimesh(mesh)
    lo, hi = scene.bounds
    diag = float(np.linalg.norm(hi - lo))
    return EvalScene(name, scene, mesh, camera, (lo + hi) / 2.0, 0.9 * diag, (0.2 * diag, 0.35 * diag))


def _visible(points: np.ndarray, scene: Scene, camera: Camera, T: np.ndarray) -> np.ndarray:
    mask = fov_mask(points, T[None], camera)[0]
    idx = np.flatnonzero(mask)
    C = -T[:3, :3].T @ T[:3, 3]
    mask[idx] = ~scene.occluded_segments(points[idx], np.broadcast_to(C, (idx.size, 3)))
    return mask


def sample_pose(
    es: EvalScene, range_name: str, rng: np.random.Generator, normals: np.ndarray, points: np.ndarray
) -> np.ndarray:
    """One query pose of a range: ``(4, 4)`` T_cw."""
    for _ in range(100):
        if range_name == "database":
            d = rng.normal(size=3)
            d /= np.linalg.norm(d)
            position = es.center + d * es.database_radius * rng.uniform(0.85, 1.1)
            target = es.center + rng.normal(size=3) * 0.04 * es.database_radius
        else:
            i = int(rng.integers(points.shape[0]))
            n = normals[i] + rng.normal(size=3) * 0.3
            n /= np.linalg.norm(n)
            position = points[i] + n * rng.uniform(*es.closer_distance)
            target = points[i] + rng.normal(size=3) * 0.02 * es.database_radius
        T = look_at_T_cw(position[None], target)[0]
        # Keep poses that see their target (not from inside a body or behind a wall).
        if not es.scene.occluded_segments(target[None] + 0.0, position[None])[0] or range_name == "database":
            return T
    return T


def _predictions(stored, T: np.ndarray, lights, cfg: EvalConfig) -> dict:
    r = score(stored.landmarks, stored.scene, stored.camera, T[None], lights, normals=stored.normals,
              perturbation=cfg.perturbation, lighting=cfg.lighting)  # fmt: skip
    return {"lidia": float(r.lidia[0]), "fif": float(r.fif[0]), "graded": float(r.graded[0]),
            "n_geo": int(r.n_geo[0]), "n_lidia": int(r.n_lidia[0])}  # fmt: skip


def _localize_at(es: EvalScene, fmap: FeatureMap, stored, T: np.ndarray, lights, range_name: str, seed: int,
                 params: LocalizeParams):  # fmt: skip
    rp = RenderParams(seed=seed)
    shot = render(es.scene, es.camera, T, lights, rp)
    visible = _visible(fmap.points, stored.scene, es.camera, T)  # the map's scene: its epsilon suits its landmarks
    if range_name == "database":
        refs = database_references(fmap, T, params.n_references)
    else:
        refs = nearby_references(es.scene, es.camera, T, lights, fmap, params, rp, np.random.default_rng(seed))
    return localize(shot.image, T, es.camera, fmap.points, visible, refs, params, seed)


def run(
    es: EvalScene, cfg: EvalConfig, out: Path, store=None, progress: Callable[[str, int, int], None] | None = None
) -> dict:
    """Build the map, run both experiments, write results.json, table.md and the plots under ``out``: with the
    scene's camera at ``cfg.image_scale`` times its resolution."""
    from lidia_core.evaluation import require_extras

    require_extras("cv2", "matplotlib")
    from scipy.stats import spearmanr

    from lidia_core.evaluation import plots
    from lidia_core.ingest import consistency

    started = time.perf_counter()
    if cfg.image_scale != 1.0:
        es = replace(es, camera=es.camera.scaled(cfg.image_scale))
    out.mkdir(parents=True, exist_ok=True)
    report = progress or (lambda stage, i, n: None)
    mp = MapBuildParams(n_images=cfg.n_db_images, radii=(es.database_radius, 0.45 * es.database_radius),
                        center=tuple(es.center))  # fmt: skip
    report("map", 0, 1)
    fmap = build_feature_map(es.scene, es.camera, mp)
    stored = _store_map(es, fmap, out, store)
    report("map", 1, 1)
    import trimesh

    _, normals = consistency(fmap.points, trimesh.Trimesh(es.scene.vertices, es.scene.faces, process=False), 1e-3)
    params = LocalizeParams()
    close_params = LocalizeParams(n_references=2 if cfg.quick else 3)
    rng = np.random.default_rng(cfg.seed)
    suns = {name: Sun(direction) for name, direction in cfg.suns.items()}

    fidelity: list[dict] = []
    total = len(RANGES) * len(suns) * cfg.n_fidelity
    for r_name in RANGES:
        for s_name, sun in suns.items():
            for _ in range(cfg.n_fidelity):
                T = sample_pose(es, r_name, rng, normals, fmap.points)
                seed = cfg.seed * 100003 + len(fidelity)
                loc = _localize_at(
                    es, fmap, stored, T, [sun], r_name, seed, params if r_name == "database" else close_params
                )
                pred = _predictions(stored, T, [sun], cfg)
                fidelity.append({
                    "range": r_name, "sun": s_name, "T_cw": T.tolist(), **pred,
                    "q_det": quality_of(fmap.points, loc.det_idx, T), "q_match": quality_of(fmap.points, loc.match_idx, T),
                    "q_inlier": quality_of(fmap.points, loc.inlier_idx, T) if loc.success else 0.0,
                    "n_det": int(loc.det_idx.size), "n_match": int(loc.match_idx.size),
                    "n_inlier": int(loc.inlier_idx.size) if loc.success else 0, "localized": loc.success,
                    "translation_error": _finite(loc.translation_error), "rotation_error_deg": _finite(loc.rotation_error_deg),
                })  # fmt: skip
                report("fidelity", len(fidelity), total)

    views: list[dict] = []
    total = len(RANGES) * len(suns) * cfg.n_view_positions
    for r_name in RANGES:
        for s_name, sun in suns.items():
            for _ in range(cfg.n_view_positions):
                position = -(T := sample_pose(es, r_name, rng, normals, fmap.points))[:3, :3].T @ T[:3, 3]
                choice = best_view(
                    stored.landmarks,
                    stored.scene,
                    stored.camera,
                    position,
                    [sun],
                    n_directions=cfg.n_directions,
                    normals=stored.normals,
                    perturbation=cfg.perturbation,
                    lighting=cfg.lighting,
                )
                row = {"range": r_name, "sun": s_name, "position": position.tolist()}
                for k, predictor in enumerate(VIEW_PREDICTORS):
                    seed = cfg.seed * 200003 + len(views) * 3 + k
                    T_best = choice.best[predictor].T_cw
                    loc = _localize_at(
                        es, fmap, stored, T_best, [sun], r_name, seed, params if r_name == "database" else close_params
                    )
                    row[predictor] = {"quality": choice.best[predictor].quality, "T_cw": T_best.tolist(),
                                      "localized": loc.success, "translation_error": _finite(loc.translation_error),
                                      "rotation_error_deg": _finite(loc.rotation_error_deg)}  # fmt: skip
                views.append(row)
                report("views", len(views), total)

    summary = {r: _summarize(r, fidelity, views, spearmanr) for r in RANGES}
    results = {
        "scene": es.name,
        "config": asdict(cfg),
        "camera": es.camera.to_dict(),  # the images' camera (the scene's, at cfg.image_scale)
        "map": {
            "n_landmarks": int(fmap.points.shape[0]),
            "n_images": len(fmap.images),
            "mean_track_length": float(fmap.track_lengths.mean()) if fmap.track_lengths.size else 0.0,
            "checksum": stored.checksum,
        },  # fmt: skip
        "summary": summary,
        "paper_table_i": PAPER_TABLE_I,
        "thresholds": [list(t) for t in THRESHOLDS],
        "fidelity": fidelity,
        "views": views,
        "seconds": round(time.perf_counter() - started, 1),
    }
    (out / "results.json").write_text(json.dumps(results, indent=2, allow_nan=False))
    (out / "table.md").write_text(markdown_table(results))
    plots.fidelity_plots(results, out)
    return results


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _store_map(es: EvalScene, fmap: FeatureMap, out: Path, store):
    """The map enters the store through the normal ingest code, and is read back from it."""
    from lidia_core.ingest import ingest_points
    from lidia_core.store import MapStore

    inputs = out / "map_inputs"
    inputs.mkdir(parents=True, exist_ok=True)
    np.save(inputs / "landmarks.npy", fmap.points)
    es.mesh.export(inputs / "mesh.ply")
    (inputs / "camera.json").write_text(json.dumps(es.camera.to_dict()))
    bundle = ingest_points(inputs / "landmarks.npy", camera=es.camera, mesh_path=inputs / "mesh.ply")
    store = store or MapStore(out / "store")
    name = f"eval-{es.name}"
    store.save(name, bundle, replace=True)
    return store.load(name)


def _summarize(range_name: str, fidelity: list[dict], views: list[dict], spearmanr) -> dict:
    rows = [f for f in fidelity if f["range"] == range_name]
    out: dict = {"n_poses": len(rows), "localized": sum(f["localized"] for f in rows)}
    actual = np.array([f["q_inlier"] for f in rows])
    for predictor in FIDELITY_PREDICTORS:
        pred = np.array([f[predictor] for f in rows])
        rho = spearmanr(pred, actual).statistic if len(rows) > 2 and np.ptp(actual) > 0 and np.ptp(pred) > 0 else None
        out[predictor] = {
            "spearman_vs_inlier": None if rho is None or not np.isfinite(rho) else float(rho),
            **{f"median_diff_{ref}": float(np.median(pred - np.array([f[f"q_{ref}"] for f in rows]))) if rows else None
               for ref in ("det", "match", "inlier")},
        }  # fmt: skip
    vrows = [v for v in views if v["range"] == range_name]
    table = {}
    for predictor in VIEW_PREDICTORS:
        shares = []
        for t_max, r_max in THRESHOLDS:
            ok = [v[predictor]["localized"] and v[predictor]["translation_error"] <= t_max
                  and v[predictor]["rotation_error_deg"] <= r_max for v in vrows]  # fmt: skip
            shares.append(100.0 * float(np.mean(ok)) if ok else None)
        table[predictor.upper()] = shares
    out["table_i"] = table
    out["n_positions"] = len(vrows)
    return out


def markdown_table(results: dict) -> str:
    """Table I (ours beside the paper's) and the prediction-fidelity figures, as markdown."""
    lines = [f"# LIDIA evaluation: {results['scene']}", ""]
    lines += [f"Map: {results['map']['n_landmarks']} landmarks from {results['map']['n_images']} database images; "
              f"{'quick' if results['config']['quick'] else 'full'} run, seed {results['config']['seed']}, "
              f"{results['seconds']} s.", ""]  # fmt: skip
    config = results["config"]
    lines += [f"Predictions under the paper's `{config.get('perturbation', 'world')}` perturbation (the product's "
              f"default is `camera`) and the `{config.get('lighting', 'paper')}` lighting rule.", ""]  # fmt: skip
    for r in RANGES:
        s = results["summary"][r]
        paper = PAPER_TABLE_I[r]
        lines += [f"## {r.capitalize()} range: view selection ({s['n_positions']} positions)", "",
                  "| localized within | FIF (ours) | LIDIA (ours) | graded (ours) | FIF (paper) | LIDIA (paper) |",
                  "|---|---|---|---|---|---|"]  # fmt: skip
        for i, (t, a) in enumerate(THRESHOLDS):
            ours = [s["table_i"][k][i] for k in ("FIF", "LIDIA", "GRADED")]
            cells = [f"{v:.1f}%" if v is not None else "–" for v in ours]
            lines.append(
                f"| {t} m, {a}° | {cells[0]} | {cells[1]} | {cells[2]} | {paper['FIF'][i]}% | {paper['LIDIA'][i]}% |"
            )
        lines += ["", f"Prediction fidelity ({s['n_poses']} poses, {s['localized']} localized):", "",
                  "| predictor | Spearman vs Q(P_inlier) | median pred − Q(P_det) | − Q(P_match) | − Q(P_inlier) |",
                  "|---|---|---|---|---|"]  # fmt: skip
        for p in FIDELITY_PREDICTORS:
            f = s[p]
            rho = f"{f['spearman_vs_inlier']:.2f}" if f["spearman_vs_inlier"] is not None else "–"
            lines.append(
                f"| {p.upper()} | {rho} | {f['median_diff_det']:.2f} | {f['median_diff_match']:.2f} | {f['median_diff_inlier']:.2f} |"
            )
        lines.append("")
    return "\n".join(lines)
