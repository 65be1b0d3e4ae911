"""The generated demo: a spacecraft with self-occlusion, reproducible landmarks, the paper's camera."""

from __future__ import annotations

import numpy as np

from lidia_core import score
from lidia_core.demo import demo_camera, demo_ring, demo_scene, demo_suns


def test_demo_is_reproducible_and_spacecraft_sized():
    a, b = demo_scene(), demo_scene()
    assert a.landmarks.checksum == b.landmarks.checksum
    assert a.scene.checksum == b.scene.checksum
    assert len(a.landmarks) == 3000
    extent = np.ptp(a.landmarks.points, axis=0)
    assert 10.0 < extent.max() < 20.0 and extent.min() > 1.0  # a few metres across, panels widest
    assert a.mesh.body_count >= 6


def test_demo_camera_is_the_papers():
    cam = demo_camera()
    assert (cam.width, cam.height, cam.fx) == (640, 480, 500.0)


def test_demo_ring_sees_the_spacecraft_with_self_occlusion_and_dark_sides():
    demo = demo_scene()
    T = demo_ring(12)
    for sun in demo_suns().values():
        result = score(demo.landmarks, demo.scene, demo.camera, T, [sun])
        assert np.all(result.n_fov > 0.9 * len(demo.landmarks))  # the whole craft is in view
        assert np.all(result.n_geo < 0.7 * result.n_fov)  # the far side is hidden
        assert np.all(result.n_lidia < result.n_geo)  # some of the visible side is dark
