"""The perception pipeline: a known pose is recovered under good light; a tiny end-to-end run writes every output."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lidia_core import Sun, look_at_T_cw
from lidia_core.demo import demo_camera, spacecraft_mesh
from lidia_core.evaluation.experiments import EvalConfig, make_scene, run
from lidia_core.evaluation.localize import LocalizeParams, database_references, localize, nearby_references, pose_errors
from lidia_core.evaluation.mapping import MapBuildParams, build_feature_map
from lidia_core.evaluation.render import RenderParams, render


@pytest.fixture(scope="module")
def small_map():
    es = make_scene("demo", spacecraft_mesh(), demo_camera())
    params = MapBuildParams(n_images=12, radii=(es.database_radius, 0.45 * es.database_radius), center=tuple(es.center))
    return es, build_feature_map(es.scene, es.camera, params)


def _visible(es, points, T):
    """P_geo at T with a surface epsilon that suits landmarks lying up to a few millimetres off the mesh."""
    from lidia_core import Scene
    from lidia_core.evaluation.experiments import _visible

    return _visible(points, Scene(es.scene.vertices, es.scene.faces, 0.01), es.camera, T)


def test_feature_map_landmarks_lie_on_the_surface_and_have_tracks(small_map):
    import trimesh

    es, fmap = small_map
    assert fmap.points.shape[0] > 300 and np.all(fmap.track_lengths >= 2)
    _, distance, _ = trimesh.proximity.closest_point(es.mesh, fmap.points)
    assert np.quantile(distance, 0.95) < 0.02  # back-projected with the rendered depth: on the surface
    observed = np.concatenate([im.landmark_idx[im.landmark_idx >= 0] for im in fmap.images])
    assert np.array_equal(np.bincount(observed, minlength=len(fmap.points)) >= 2, np.ones(len(fmap.points), bool))


def test_pipeline_recovers_a_known_pose_under_good_light(small_map):
    es, fmap = small_map
    T = look_at_T_cw([[11.0, 6.0, 5.0]], es.center)[0]
    light = [Sun((0.0, 0.0, 1.0), frame="camera")]  # from behind the camera: all it sees is lit
    shot = render(es.scene, es.camera, T, light, RenderParams(seed=3))
    refs = database_references(fmap, T, 4)
    loc = localize(shot.image, T, es.camera, fmap.points, _visible(es, fmap.points, T), refs, LocalizeParams(), seed=3)
    assert loc.success
    assert loc.translation_error < 0.05 and loc.rotation_error_deg < 0.3
    assert loc.inlier_idx.size >= 30
    assert set(loc.inlier_idx.tolist()) <= set(np.flatnonzero(_visible(es, fmap.points, T)).tolist()) | set(
        loc.match_idx.tolist()
    )


def test_closer_range_with_nearby_references(small_map):
    es, fmap = small_map
    T = look_at_T_cw([[5.0, 3.0, 3.0]], [0.5, 0.3, 1.0])[0]
    light = [Sun((0.0, 0.0, -1.0)), Sun((-1.0, 0.0, 0.0))]
    refs = nearby_references(
        es.scene, es.camera, T, light, fmap, LocalizeParams(), RenderParams(), np.random.default_rng(0)
    )
    assert sum((r.landmark_idx >= 0).sum() for r in refs) > 20
    shot = render(es.scene, es.camera, T, light, RenderParams(seed=4))
    loc = localize(shot.image, T, es.camera, fmap.points, _visible(es, fmap.points, T), refs, LocalizeParams(), seed=4)
    assert loc.success and loc.translation_error < 0.05 and loc.rotation_error_deg < 0.5


def test_pose_errors_of_known_offsets():
    T = look_at_T_cw([[5.0, 0.0, 0.0]], [0.0, 0.0, 0.0])[0]
    moved = look_at_T_cw([[5.0, 0.3, 0.4]], [0.0, 0.3, 0.4])[0]
    t, r = pose_errors(moved, T)
    assert t == pytest.approx(0.5) and r == pytest.approx(0.0, abs=1e-6)


def test_a_dark_query_does_not_localize(small_map):
    es, fmap = small_map
    T = look_at_T_cw([[12.0, 0.0, 0.0]], es.center)[0]
    shot = render(es.scene, es.camera, T, [Sun((1.0, 0.0, 0.0))])  # lights the far side only
    loc = localize(shot.image, T, es.camera, fmap.points, _visible(es, fmap.points, T), database_references(fmap, T, 3),
                   LocalizeParams(), seed=0)  # fmt: skip
    assert not loc.success and loc.inlier_idx.size == 0


#: Images at half the demo camera's size (f = 250 px): a quarter of the pixels to render and search, and still
#: enough features that, with TINY's seed, a closer-range pose and a closer-range view localize, so that every
#: output (the Spearman correlations, Table I's shares) is computed from real values rather than left empty.
TINY = EvalConfig(quick=True, seed=5, suns={"from +x": (-1.0, 0.0, 0.0), "from +z": (0.0, 0.0, -1.0)}, n_db_images=10,
                  n_fidelity=2, n_view_positions=1, n_directions=40, image_scale=0.5)  # fmt: skip


def test_tiny_end_to_end_run_writes_every_output_with_sane_values(tmp_path):
    es = make_scene("demo", spacecraft_mesh(), demo_camera())
    results = run(es, TINY, tmp_path / "a")
    for name in ("results.json", "table.md", "fidelity_database.png", "fidelity_closer.png"):
        assert (tmp_path / "a" / name).stat().st_size > 100
    doc = json.loads((tmp_path / "a" / "results.json").read_text())
    assert doc["config"]["image_scale"] == 0.5 and doc["camera"]["width"] == 320  # the images it was run with
    assert len(doc["fidelity"]) == 8 and len(doc["views"]) == 4 and doc["map"]["n_landmarks"] > 100
    for row in doc["fidelity"]:
        assert 0.0 <= row["lidia"] <= row["fif"] + 1e-9
        assert row["q_inlier"] <= row["q_det"] + row["q_match"] + row["fif"]  # bounded by what was visible
        assert row["n_inlier"] <= row["n_match"] + row["n_det"] + 1000
    for r in ("database", "closer"):
        for shares in doc["summary"][r]["table_i"].values():
            assert all(v is None or 0.0 <= v <= 100.0 for v in shares)
            assert shares == sorted(shares)  # looser thresholds admit at least as many
    assert any(row["localized"] and row["n_inlier"] > 0 for row in doc["fidelity"])
    assert any(doc["summary"][r][p]["spearman_vs_inlier"] is not None for r in ("database", "closer")
               for p in ("lidia", "fif", "graded"))  # fmt: skip
    assert any(v > 0.0 for r in ("database", "closer") for shares in doc["summary"][r]["table_i"].values()
               for v in shares if v is not None)  # fmt: skip
    assert "| 0.05 m, 0.4° |" in (tmp_path / "a" / "table.md").read_text()
    # The map went through the store and comes back with its checksum.
    from lidia_core.store import MapStore

    assert MapStore(tmp_path / "a" / "store").load("eval-demo").checksum == results["map"]["checksum"]
    # Seeds fixed: a rerun gives the same numbers.
    again = run(es, TINY, tmp_path / "b")
    assert again["fidelity"] == results["fidelity"] and again["views"] == results["views"]
