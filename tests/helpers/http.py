"""Requests and answers of the service's tests: a ring of poses, problem bodies, metrics, an upload."""

from __future__ import annotations

import io

import httpx
import numpy as np

from lidia_core import look_at_T_cw
from lidia_core.demo import demo_scene

SUN = {"type": "sun", "direction": [-1.0, 0.3, -0.2]}


def ring_request(n: int = 6, **extra) -> tuple[dict, np.ndarray]:
    angles = np.linspace(0, 2 * np.pi, n, endpoint=False)
    T = look_at_T_cw(np.stack([13 * np.cos(angles), 13 * np.sin(angles), np.full(n, 3.0)], axis=1), [0.0, 0.0, 0.0])
    return {"poses": [{"T_cw": t.tolist()} for t in T], "lights": [SUN], **extra}, T


def assert_problem(response: httpx.Response, status: int, code: str) -> dict:
    assert response.status_code == status, response.text
    assert response.headers["content-type"].startswith("application/problem+json")
    body = response.json()
    assert body["type"] == f"urn:lidia:problem:{code}" and body["status"] == status and body["title"] and body["detail"]
    return body


def metric_value(http: httpx.Client, name: str, **labels) -> float:
    text = http.get("/metrics").text
    total = 0.0
    for line in text.splitlines():
        if line.startswith(name + "{") and all(f'{k}="{v}"' in line for k, v in labels.items()):
            total += float(line.rsplit(" ", 1)[1])
    return total


def upload_files(tmp_path):
    demo = demo_scene(n_landmarks=600, seed=11)
    buf = io.BytesIO()
    np.save(buf, demo.landmarks.points)
    mesh = demo.mesh.export(file_type="ply")
    return demo, {"landmarks": ("any/../name.npy", buf.getvalue()), "mesh": ("craft.ply", mesh)}
