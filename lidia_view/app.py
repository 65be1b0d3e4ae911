"""The 3D view: a viser server on one map, over the service's engine (its map cache and cached light masks).

Scene tree (world frame, metres; every camera in viser's convention, which is our optical frame):

- ``/map/mesh`` (shaded) and ``/map/landmarks``, coloured by their set for the selected pose
  (:mod:`lidia_view.model`) or by the graded weight;
- ``/lights/sun_K`` (an arrow along the light), ``/lights/spot_K`` (its cone); a camera-mounted light is drawn on
  the selected camera, ``/poses/I/light_K``;
- ``/poses/I``: the poses as frusta coloured by the predictor shown (a legend gives the scale), ``/fif/I`` the FIF
  ones beside them on demand; ``/best/NAME`` the best view of each predictor; ``/plan/path`` and ``/plan/I``.

Every GUI change only records what is asked and wakes one worker thread, which re-scores through the engine
(the latest request wins), so the view never runs a ray cast on viser's event loop, nor on a service request.
The view writes nothing: it only reads the map.
"""

from __future__ import annotations

import contextlib
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from lidia_core import InvalidInput, LidiaError, look_at_T_cw
from lidia_core.geometry import camera_centers, invert_pose, matrix_to_quat_wxyz
from lidia_service.schemas import (
    BestViewRequest,
    LightsFile,
    QualityRequest,
    T_cw_to_wire,
    lights_from_specs,
    parse_model,
    poses_to_T_cw,
)
from lidia_view.model import (
    CLASS_COLORS,
    CLASS_NAMES,
    RAMP,
    landmark_colors,
    landmark_sets,
    quality_scale,
    ramp_colors,
    sun_angles,
    sun_direction,
)

PREDICTORS = ("lidia", "fif", "graded")
BEST_COLORS = {"lidia": (255, 120, 0), "fif": (0, 120, 255), "graded": (0, 180, 60)}
PLAN_COLOR = (220, 30, 120)


class ViewUnavailable(LidiaError):
    """viser (the ``view`` extra) is not installed."""

    code = "view_unavailable"


def require_viser():
    try:
        import viser
    except ImportError:
        raise ViewUnavailable("the 3D view needs viser: pip install 'lidia[view]'") from None
    return viser


@dataclass
class ViewState:
    """What the GUI asks for."""

    sun_on: bool
    azimuth_deg: float
    elevation_deg: float
    metric: str = "trace"
    predictor: str = "lidia"
    landmarks: str = "sets"
    fif_beside: bool = False
    selected: int = 0


@dataclass
class Shown:
    """What the scene shows now (read by tests and the GUI)."""

    lights: list = field(default_factory=list)
    metric: str = ""
    response: object = None
    plan_response: object = None
    best: object = None
    scale: tuple[float, float] = (0.0, 1.0)
    frustum_colors: np.ndarray | None = None
    counts: dict = field(default_factory=dict)
    seconds: float = 0.0


def ring_poses(points: np.ndarray, n: int = 24) -> list:
    """Default poses: ``n`` cameras on a horizontal ring around the map, 1.2 × its diagonal from the centre, a
    third of that above it, looking at the centre; wire poses."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    centre, radius = (lo + hi) / 2, 1.2 * float(np.linalg.norm(hi - lo))
    a = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    positions = centre + np.stack([radius * np.cos(a), radius * np.sin(a), np.full(n, radius / 3)], axis=1)
    return [{"T_cw": T_cw_to_wire(T)["T_cw"]} for T in look_at_T_cw(positions, centre)]


class View:
    """A viser server showing one map of ``engine``; ``start()`` it, ``stop()`` it (or use it as a context)."""

    def __init__(self, engine, map_id: str, *, poses: list | None = None, camera_frame: str = "optical",
                 lights: list | None = None, best_view_at=None, plan: list | None = None,
                 host: str = "127.0.0.1", port: int = 8080, n_directions: int = 500):  # fmt: skip
        self.engine, self.map_id = engine, map_id
        self.stored = engine.get_map(map_id)
        self.lights = parse_model(LightsFile, {"lights": lights or []}, "lights").lights
        self.poses = poses if poses is not None else ring_poses(self.stored.landmarks.points)
        self.camera_frame = camera_frame
        self.T_cw = poses_to_T_cw(parse_model(QualityRequest, {"poses": self.poses, "camera_frame": camera_frame},
                                              "poses").poses, camera_frame)  # fmt: skip
        if len(self.T_cw) == 0:
            raise InvalidInput("poses", "the view needs at least one pose")
        self.plan_poses = parse_model(QualityRequest, {"poses": plan}, "plan").poses if plan else None
        self.plan_T_cw = poses_to_T_cw(self.plan_poses, "optical", "plan") if plan else None
        self.best_view_at = None if best_view_at is None else [float(v) for v in best_view_at]
        self.n_directions = n_directions
        self.host, self.port = host, port
        suns = [i for i, s in enumerate(self.lights) if s.type == "sun" and s.frame == "world"]
        self._sun_index = suns[0] if suns else None
        az, el = sun_angles(self.lights[suns[0]].direction) if suns else (0.0, 30.0)
        self.state = ViewState(sun_on=bool(suns), azimuth_deg=round(az, 1), elevation_deg=round(el, 1))
        self._initial_angles = (self.state.azimuth_deg, self.state.elevation_deg)
        self.has_graded = self.stored.normals is not None and self.stored.scene is not None
        #: The scene is drawn about the map's centre: viser draws in float32, which a map far from its origin
        #: (UTM-like coordinates) would not survive. A point X of the map is at X − origin in the viewer.
        self.origin = self._bounds()[0]
        self.shown = Shown()
        self.node_names: list[str] = []
        self.server = None
        self._cond = threading.Condition()
        self._asked = 0
        self._done = 0
        self._stopping = False
        self._worker: threading.Thread | None = None
        self.n_updates = 0  # updates shown so far (several GUI changes in a row are shown once)
        self.error: str | None = None

    # ------------------------------------------------------------------------------------------------------------
    def light_specs(self, state: ViewState) -> list:
        """The wire lights for ``state``: the given ones, the first world sun moved to the sliders' angles."""
        specs = [s.model_dump() for s in self.lights]
        if self._sun_index is not None:
            specs.pop(self._sun_index)
        if state.sun_on:
            sun = {"type": "sun", "direction": sun_direction(state.azimuth_deg, state.elevation_deg).tolist()}
            if self._sun_index is not None:
                given = self.lights[self._sun_index]
                sun["intensity"] = given.intensity
                if (state.azimuth_deg, state.elevation_deg) == self._initial_angles:  # sliders not moved yet
                    sun["direction"] = list(given.direction)
            specs.insert(self._sun_index if self._sun_index is not None else 0, sun)
        return [spec.model_dump() for spec in parse_model(LightsFile, {"lights": specs}, "lights").lights]

    def _bounds(self):
        pts = self.stored.landmarks.points
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        return (lo + hi) / 2, float(np.linalg.norm(hi - lo))

    # ------------------------------------------------------------------------------------------------------------
    def start(self) -> View:
        viser = require_viser()
        with contextlib.redirect_stdout(sys.stderr):  # viser's banner is a message, not a result
            self.server = viser.ViserServer(host=self.host, port=self.port, label=f"LIDIA · {self.map_id}",
                                            verbose=False)  # fmt: skip
        self.port = self.server.get_port()
        self.server.gui.configure_theme(show_share_button=False)  # no tunnel to the outside: the view stays local
        self._build_scene()
        self._build_gui()
        self._worker = threading.Thread(target=self._work, name="lidia-view", daemon=True)
        self._worker.start()
        self.request_update()
        return self

    def stop(self) -> None:
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        if self._worker is not None:
            self._worker.join(timeout=30)
        if self.server is not None:
            with contextlib.redirect_stdout(sys.stderr):
                self.server.stop()

    def __enter__(self) -> View:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/"

    # ------------------------------------------------------------------------------------------------------------
    def _add(self, name: str, handle):
        if name not in self.node_names:
            self.node_names.append(name)
        return handle

    def _build_scene(self) -> None:
        scene, stored = self.server.scene, self.stored
        scene.set_up_direction("+z")
        scene.configure_environment_map(None)  # no HDRI to fetch: the default lights shade the mesh
        scene.add_light_ambient("/shading/ambient", intensity=0.6)  # faces away from them stay readable
        centre, diag = self._bounds()
        if stored.scene is not None:
            self._add("/map/mesh", scene.add_mesh_simple(
                "/map/mesh", (stored.scene.vertices - self.origin).astype(np.float32),
                stored.scene.faces.astype(np.uint32),
                color=(175, 180, 190), flat_shading=True, side="double"))  # fmt: skip
        self.cloud = self._add("/map/landmarks", scene.add_point_cloud(
            "/map/landmarks", (stored.landmarks.points - self.origin).astype(np.float32),
            np.broadcast_to(CLASS_COLORS[0], (len(stored.landmarks), 3)).copy(),
            point_size=0.005 * diag, point_shape="circle", precision="float32"))  # fmt: skip
        cam = stored.camera
        self._fov = 2 * float(np.arctan2(cam.height / 2, cam.fy))
        self._aspect = cam.width / cam.height
        self._frustum_scale = 0.06 * diag
        self.frusta = []
        for i, T in enumerate(self.T_cw):
            h = self._frustum(f"/poses/{i}", T, (128, 128, 128), self._frustum_scale)
            h.on_click(lambda event, i=i: self.select(i))
            self.frusta.append(h)
        self.fif_frusta: list = []
        self.light_nodes: list = []
        self.mounted_nodes: list = []
        self.best_frusta: dict = {}
        if self.plan_T_cw is not None:
            c = camera_centers(self.plan_T_cw) - self.origin
            if len(c) > 1:
                self._add("/plan/path", scene.add_line_segments(
                    "/plan/path", np.stack([c[:-1], c[1:]], axis=1).astype(np.float32), PLAN_COLOR,
                    thickness=0.004 * diag))  # fmt: skip
            self.plan_frusta = [self._frustum(f"/plan/{k}", T, PLAN_COLOR, 0.6 * self._frustum_scale)
                                for k, T in enumerate(self.plan_T_cw)]  # fmt: skip
        reach = max(float(np.linalg.norm(camera_centers(self.T_cw) - centre, axis=1).max(initial=0.0)), diag)
        self.server.initial_camera.position = tuple(1.45 * reach * np.array([0.55, -0.62, 0.56]))
        self.server.initial_camera.look_at = (0.0, 0.0, 0.0)
        self.server.initial_camera.up = (0.0, 0.0, 1.0)

    def _frustum(self, name: str, T_cw: np.ndarray, color, scale: float):
        T_wc = invert_pose(T_cw)
        handle = self.server.scene.add_camera_frustum(
            name, fov=self._fov, aspect=self._aspect, scale=scale, color=tuple(int(v) for v in color),
            wxyz=tuple(matrix_to_quat_wxyz(T_wc[:3, :3])), position=tuple(T_wc[:3, 3] - self.origin),
            thickness=0.08 * scale,
        )  # fmt: skip
        return self._add(name, handle)

    def _cone(self, name: str, apex, axis, half_angle: float, length: float, color, **kw):
        axis = np.asarray(axis, float) / np.linalg.norm(axis)
        e1 = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(axis, e1)
        phi = np.linspace(0, 2 * np.pi, 33)
        rim = np.asarray(apex) + length * (np.cos(half_angle) * axis + np.sin(half_angle) * (
            np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2))  # fmt: skip
        segments = [np.stack([rim[:-1], rim[1:]], axis=1), np.stack([np.broadcast_to(apex, (8, 3)), rim[:-1:4]], 1)]
        return self._add(name, self.server.scene.add_line_segments(
            name, np.concatenate(segments).astype(np.float32), color, thickness=0.01 * length, **kw))  # fmt: skip

    def _draw_world_lights(self, specs: list) -> None:
        diag = self._bounds()[1]
        for k, spec in enumerate(specs):
            if spec["frame"] != "world":
                continue
            d = np.asarray(spec["direction"], float)
            d /= np.linalg.norm(d)
            if spec["type"] == "sun":
                start, end = -1.1 * diag * d, -0.6 * diag * d  # towards the map's centre
                h = self._add(f"/lights/sun_{k}", self.server.scene.add_arrows(
                    f"/lights/sun_{k}", np.array([[start, end]], dtype=np.float32), (255, 190, 0),
                    shaft_radius=0.012 * diag, head_radius=0.03 * diag, head_length=0.08 * diag))  # fmt: skip
            else:
                h = self._cone(f"/lights/spot_{k}", np.asarray(spec["position"]) - self.origin, d, np.deg2rad(spec["half_angle_deg"]),
                               0.4 * diag, (255, 190, 0))  # fmt: skip
            self.light_nodes.append(h)

    def _remove(self, handles: list) -> None:
        for handle in handles:
            handle.remove()
            self.node_names.remove(handle.name)
        handles.clear()

    def _draw_mounted_lights(self, specs: list, selected: int) -> None:
        self._remove(self.mounted_nodes)
        length = 2.5 * self._frustum_scale
        for k, spec in enumerate(specs):
            if spec["frame"] != "camera":
                continue
            name = f"/poses/{selected}/light_{k}"
            d = np.asarray(spec["direction"], float)
            d /= np.linalg.norm(d)
            if spec["type"] == "sun":
                h = self._add(name, self.server.scene.add_arrows(
                    name, np.array([[-length * d, np.zeros(3)]], dtype=np.float32), (255, 190, 0),
                    shaft_radius=0.03 * length, head_radius=0.08 * length, head_length=0.2 * length))  # fmt: skip
            else:
                h = self._cone(name, spec["position"], d, np.deg2rad(spec["half_angle_deg"]), length, (255, 190, 0))
            self.mounted_nodes.append(h)

    # ------------------------------------------------------------------------------------------------------------
    def _build_gui(self) -> None:
        gui = self.server.gui
        s = self.state
        gui.add_markdown(f"**LIDIA** · map `{self.map_id}` · {len(self.stored.landmarks)} landmarks · "
                         f"{len(self.T_cw)} poses")  # fmt: skip
        with gui.add_folder("Sun"):
            self.sun_on = gui.add_checkbox("sun", initial_value=s.sun_on)
            self.azimuth = gui.add_slider("azimuth °", min=-180.0, max=180.0, step=0.1, initial_value=s.azimuth_deg)
            self.elevation = gui.add_slider("elevation °", min=-90.0, max=90.0, step=0.1,
                                            initial_value=s.elevation_deg)  # fmt: skip
        predictors = PREDICTORS if self.has_graded else PREDICTORS[:2]
        self.predictor = gui.add_dropdown("predictor", predictors, initial_value=s.predictor)
        self.metric = gui.add_dropdown("metric", ("trace", "logdet", "min_eig"), initial_value=s.metric)
        self.landmark_mode = gui.add_dropdown("landmarks", ("sets", "graded weight") if self.has_graded else ("sets",),
                                              initial_value="sets")  # fmt: skip
        self.fif_beside = gui.add_checkbox("FIF beside", initial_value=False)
        self.pose = gui.add_slider("pose", min=0, max=max(len(self.T_cw) - 1, 1), step=1, initial_value=0,
                                   disabled=len(self.T_cw) < 2)  # fmt: skip
        self.legend = gui.add_html("")
        self.numbers = gui.add_markdown("scoring…")
        for handle in (self.sun_on, self.azimuth, self.elevation, self.predictor, self.metric, self.landmark_mode,
                       self.fif_beside, self.pose):  # fmt: skip
            handle.on_update(lambda _event: self.request_update())

    def select(self, i: int) -> None:
        """Select pose ``i`` (a click on its frustum does this)."""
        self.pose.value = int(i)

    def _read_state(self) -> ViewState:
        return ViewState(
            sun_on=bool(self.sun_on.value), azimuth_deg=float(self.azimuth.value),
            elevation_deg=float(self.elevation.value), metric=str(self.metric.value),
            predictor=str(self.predictor.value), landmarks="graded" if self.landmark_mode.value != "sets" else "sets",
            fif_beside=bool(self.fif_beside.value), selected=int(self.pose.value),
        )  # fmt: skip

    # ------------------------------------------------------------------------------------------------------------
    def request_update(self) -> None:
        """Ask the worker to show the GUI's current state; returns at once."""
        with self._cond:
            self._asked += 1
            self._cond.notify_all()

    def wait_settled(self, timeout: float = 30.0) -> bool:
        """Wait until every update asked so far is shown; False on timeout."""
        deadline = time.monotonic() + timeout
        with self._cond:
            target = self._asked
            while self._done < target:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
        return True

    def _work(self) -> None:
        while True:
            with self._cond:
                while self._done >= self._asked and not self._stopping:
                    self._cond.wait()
                if self._stopping:
                    return
                target = self._asked
            try:
                self._apply(self._read_state())
                self.n_updates += 1
                self.error = None
            except Exception as exc:  # shown in the GUI, the view stays up
                self.error = f"{type(exc).__name__}: {exc}"
                self.numbers.content = f"**error**: {self.error}"
            with self._cond:
                self._done = max(self._done, target)
                self._cond.notify_all()

    def _apply(self, state: ViewState) -> None:
        t0 = time.perf_counter()
        specs = self.light_specs(state)
        changed_lights = specs != self.shown.lights
        request = parse_model(QualityRequest, {"poses": self.poses, "camera_frame": self.camera_frame,
                                               "lights": specs, "metric": state.metric}, "view")  # fmt: skip
        response = self.engine.score(self.map_id, request)
        plan_response = None
        if self.plan_T_cw is not None:
            plan_response = self.engine.score(
                self.map_id, request.model_copy(update={"poses": self.plan_poses, "camera_frame": "optical"})
            )
        best = self.shown.best
        if self.best_view_at is not None and (best is None or changed_lights or state.metric != self.shown.metric):
            best = self.engine.best_view(self.map_id, parse_model(BestViewRequest, {
                "position": dict(zip("xyz", self.best_view_at)), "lights": specs, "metric": state.metric,
                "n_directions": self.n_directions}, "best-view"))  # fmt: skip
        values = {p: np.array([_num(getattr(r, p)) for r in response.results]) for p in PREDICTORS}
        predictor = state.predictor if state.predictor != "graded" or self.has_graded else "lidia"
        shown = values[predictor]
        scale = quality_scale(*(values[p] for p in PREDICTORS if p != "graded" or self.has_graded))
        colors = ramp_colors(shown, *scale)
        selected = min(max(state.selected, 0), len(self.T_cw) - 1)
        lights = lights_from_specs(parse_model(LightsFile, {"lights": specs}, "lights").lights)
        sets = landmark_sets(self.stored, self.T_cw[selected], lights, self.engine.light_masks(self.stored))

        with self.server.atomic():
            for i, (h, c) in enumerate(zip(self.frusta, colors)):
                h.color = tuple(int(v) for v in c)
                h.scale = self._frustum_scale * (1.6 if i == selected else 1.0)  # the selected pose stands out
            self.cloud.colors = landmark_colors(sets, state.landmarks)
            self._show_fif(state.fif_beside, values["fif"], scale)
            if changed_lights:
                self._remove(self.light_nodes)
                self._draw_world_lights(specs)
            self._draw_mounted_lights(specs, selected)
            if best is not None:
                self._show_best(best)
            if plan_response is not None:
                pv = np.array([_num(getattr(r, predictor)) for r in plan_response.results])
                for h, c in zip(self.plan_frusta, ramp_colors(pv, *scale)):
                    h.color = tuple(int(v) for v in c)
            self.legend.content = _legend_html(predictor, state.metric, scale, state.landmarks,
                                               best is not None, self.plan_T_cw is not None)  # fmt: skip
            r = response.results[selected]
            counts = sets.counts()
            self.numbers.content = _numbers_markdown(selected, r, counts)
        self.shown = Shown(lights=specs, metric=state.metric, response=response, plan_response=plan_response,
                           best=best, scale=scale, frustum_colors=colors, counts=counts,
                           seconds=time.perf_counter() - t0)  # fmt: skip

    def _show_fif(self, on: bool, fif: np.ndarray, scale) -> None:
        if on and not self.fif_frusta:
            offsets = 1.2 * self._frustum_scale
            for i, T in enumerate(self.T_cw):
                shifted = T.copy()
                shifted[1, 3] += offsets  # one frustum size up the image (camera −y) beside the pose
                self.fif_frusta.append(self._frustum(f"/fif/{i}", shifted, (128, 128, 128), 0.5 * self._frustum_scale))
        if not on:
            self._remove(self.fif_frusta)
        for h, c in zip(self.fif_frusta, ramp_colors(fif, *scale)):
            h.color = tuple(int(v) for v in c)

    def _show_best(self, best) -> None:
        for name, choice in best.best.items():
            node = f"/best/{name}"
            T = np.array(choice.T_cw, dtype=np.float64)
            if node in self.best_frusta:
                T_wc = invert_pose(T)
                h = self.best_frusta[node]
                h.wxyz, h.position = tuple(matrix_to_quat_wxyz(T_wc[:3, :3])), tuple(T_wc[:3, 3] - self.origin)
            else:
                self.best_frusta[node] = self._frustum(node, T, BEST_COLORS.get(name, (0, 0, 0)),
                                                       1.3 * self._frustum_scale)  # fmt: skip


def _num(value) -> float:
    return -np.inf if value is None else float(value)


def _fmt(value) -> str:
    return "−∞" if value is None else f"{value:.6g}"


def _numbers_markdown(i: int, r, counts: dict) -> str:
    lines = [f"**pose {i}**", "", "| | |", "|---|---|", f"| lidia | {_fmt(r.lidia)} |", f"| fif | {_fmt(r.fif)} |"]
    if r.graded is not None:
        lines.append(f"| graded | {_fmt(r.graded)} |")
    lines += [f"| n_fov | {r.n_fov} |", f"| n_geo | {r.n_geo} |", f"| n_lidia | {r.n_lidia} |"]
    lines += [f"| {name} | {k} |" for name, k in counts.items()]
    return "\n".join(lines)


def _swatch(color) -> str:
    return f'<span style="display:inline-block;width:10px;height:10px;background:rgb{tuple(int(v) for v in color)}"></span>'


def _legend_html(predictor: str, metric: str, scale, landmarks: str = "sets", best: bool = False,
                 plan: bool = False) -> str:  # fmt: skip
    stops = ", ".join(f"rgb({r:.0f},{g:.0f},{b:.0f})" for r, g, b in RAMP)
    swatches = "landmarks: " + " ".join(f"{_swatch(c)} {name}" for name, c in zip(CLASS_NAMES, CLASS_COLORS))
    if landmarks == "graded":
        swatches += "<br>visible, lit: the graded weight d(E)·v(cos θ) from 0 to 1 on the same ramp"
    if best:
        swatches += "<br>best views: " + " ".join(f"{_swatch(c)} {name}" for name, c in BEST_COLORS.items())
    if plan:
        swatches += f"<br>{_swatch(PLAN_COLOR)} the plan's path (its poses coloured like the frusta)"
    return (f'<div style="font-size:12px;padding:4px 8px">frusta: <b>{predictor}</b> ({metric})'
            f'<div style="height:10px;background:linear-gradient(to right,{stops})"></div>'
            f'<div style="display:flex;justify-content:space-between"><span>{scale[0]:.4g}</span>'
            f'<span>{scale[1]:.4g}</span></div><div>{swatches}</div></div>')  # fmt: skip
