"""What a newcomer hits first: results that would mislead say so, and every failure names its cause."""

from __future__ import annotations

import json
import re
import shutil

import numpy as np
import pytest
from typer.testing import CliRunner

from lidia_cli.main import EXIT_INVALID_INPUT, EXIT_MAP_EXISTS, EXIT_NO_PATH, app
from lidia_core import score
from lidia_core.demo import demo_ring, demo_scene
from tests.scenes import EXAMPLES

runner = CliRunner()
POSES = EXAMPLES / "poses.json"


def lidia(*args, env=None):
    return runner.invoke(app, [str(a) for a in args], env={"COLUMNS": "200", "NO_COLOR": "1", **(env or {})})


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """A store holding the example map 'craft' (examples/landmarks.csv on examples/craft.ply)."""
    root = tmp_path_factory.mktemp("store")
    r = lidia("ingest", "points", EXAMPLES / "landmarks.csv", "--camera", EXAMPLES / "camera.json", "--mesh",
              EXAMPLES / "craft.ply", "--name", "craft", "--store", root)  # fmt: skip
    assert r.exit_code == 0, r.output
    return root


def test_score_without_lights_warns_on_stderr_and_in_the_response(store):
    r = lidia("score", "craft", "--poses", POSES, "--lights", EXAMPLES / "lights_none.json", "--store", store, "--json")
    assert r.exit_code == 0 and "lidia: warning: no light: nothing is lit" in r.stderr
    doc = json.loads(r.stdout)
    assert doc["warnings"] == ["no light: nothing is lit"]
    assert all(p["lidia"] == 0 and p["n_lidia"] == 0 and p["fif"] > 0 for p in doc["results"])  # why it warns
    r = lidia("score", "craft", "--poses", POSES, "--lights", EXAMPLES / "lights.json", "--store", store, "--json")
    assert json.loads(r.stdout)["warnings"] == [] and "warning" not in r.stderr


def test_best_view_and_plan_without_lights_warn(store):
    r = lidia("best-view", "craft", "--position", "14,0,4", "--directions", "20", "--store", store, "--json")
    assert r.exit_code == 0 and json.loads(r.stdout)["warnings"] == ["no light: nothing is lit"]
    assert "no light" in r.stderr


def test_plan_without_a_path_gives_the_reason_and_exits_no_path():
    r = lidia("plan", "demo", "--iterations", "2", "--json")
    assert r.exit_code == EXIT_NO_PATH
    doc = json.loads(r.stdout)
    assert doc["found"] is False and doc["cost"] is None and "2 iterations" in doc["reason"]
    assert r.stderr.strip().splitlines()[-1] == f"lidia: error: no path on 'demo': {doc['reason']}"


def test_plan_with_a_path_exits_zero_and_prints_no_reason():
    r = lidia("plan", "demo", "--iterations", "300", "--lights", EXAMPLES / "lights.json", "--json")
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)
    assert doc["found"] is True and doc["reason"] is None and doc["warnings"] == []


def test_rm_demo_says_it_is_built_in(store):
    r = lidia("maps", "rm", "demo", "--store", store)
    assert r.exit_code == EXIT_MAP_EXISTS and "built-in" in r.stderr and "no map named" not in r.stderr


@pytest.mark.parametrize(
    ("damage", "words"),
    [
        (lambda d: (d / "mesh_faces.npy").unlink(), "mesh_faces.npy is missing"),
        (lambda d: (d / "landmarks.npy").write_bytes((d / "landmarks.npy").read_bytes()[:-8]), "landmarks.npy is"),
        (lambda d: np.save(d / "landmark_ids.npy", np.arange(5)), "landmark_ids.npy holds (5,)"),
    ],
    ids=["deleted", "truncated", "wrong-shape"],
)
def test_maps_list_checks_each_file_against_the_manifest(tmp_path, store, damage, words):
    root = tmp_path / "store"
    shutil.copytree(store, root)
    damage(root / "maps" / "craft")
    r = lidia("maps", "list", "--store", root, "--json")
    assert r.exit_code == 0
    (entry,) = json.loads(r.stdout)
    assert entry["ok"] is False and words in entry["error"]
    assert words in lidia("maps", "list", "--store", root).stderr  # the table's warning line
    assert json.loads(lidia("maps", "list", "--store", store, "--json").stdout)[0]["ok"] is True  # the intact one


@pytest.mark.parametrize(
    ("args", "says"),
    [
        (("--metric", "foo"), "--metric: must be one of trace, logdet, min_eig; got 'foo'"),
        (("--perturbation", "left"), "--perturbation: must be one of world, camera"),
        (("--camera-frame", "lens"), "--camera-frame: must be one of optical, body"),
        (("--lights", "nope.json"), "nope.json: lights file does not exist"),
    ],
)
def test_score_errors_name_the_flag_or_the_missing_file(args, says):
    r = lidia("score", "demo", "--poses", POSES, *args)
    assert r.exit_code == EXIT_INVALID_INPUT and r.stderr.startswith("lidia: error: ") and says in r.stderr
    assert str(POSES) not in r.stderr  # the poses file is not blamed


def test_missing_and_broken_json_files_say_so(tmp_path):
    r = lidia("score", "demo", "--poses", tmp_path / "nope.json")
    assert r.exit_code == EXIT_INVALID_INPUT and "poses file does not exist" in r.stderr and "JSON" not in r.stderr
    broken = tmp_path / "broken.json"
    broken.write_text('{\n  "poses": [\n    {"T_cw": [1, 2,, 3]}\n  ]\n}\n')  # the second comma of line 3, column 20
    r = lidia("score", "demo", "--poses", broken)
    assert r.exit_code == EXIT_INVALID_INPUT and f"{broken}:3:20: not valid JSON" in r.stderr


def test_demo_logdet_prints_no_ratio_and_rank_deficient_for_minus_inf():
    r = lidia("demo", "--metric", "logdet", "--n-directions", "10", "--json")
    doc = json.loads(r.stdout)
    scene = demo_scene()
    suns = {row["sun"]: row for row in doc["suns"]}
    from lidia_core.demo import demo_suns

    expected = score(scene.landmarks, scene.scene, scene.camera, demo_ring(24), [demo_suns()["from -z"]], metric="logdet")
    assert np.isneginf(expected.lidia).any()  # a pose under the sun from -z sees too few lit landmarks
    assert suns["from -z"]["ring"]["lidia_mean"] is None
    table = lidia("demo", "--metric", "logdet", "--n-directions", "10").stdout
    row = next(line for line in table.splitlines() if "from -z" in line and "rank-deficient" in line)
    assert "inf" not in row
    lines = table.splitlines()
    top = next(i for i, line in enumerate(lines) if "LIDIA/FIF" in line)
    ratio_col = [c.strip() for c in lines[top].split("┃")].index("LIDIA/FIF")
    ring_rows = [line for line in lines[top:] if "from " in line][:5]  # the ring table's five suns
    assert len(ring_rows) == 5 and all([c.strip() for c in line.split("│")][ratio_col] == "–" for line in ring_rows)
    trace = lidia("demo", "--n-directions", "10").stdout
    ring = {row["sun"]: row["ring"] for row in json.loads(lidia("demo", "--n-directions", "10", "--json").stdout)["suns"]}
    ratio = f"{ring['from +x']['lidia_mean'] / ring['from +x']['fif_mean']:.2f}"  # under trace the ratio is shown
    assert any(c.strip() == ratio for line in trace.splitlines() if "from +x" in line for c in line.split("│"))


def test_plan_plot_summarizes_the_plots_plans_and_logs_progress_off_a_terminal(tmp_path):
    pytest.importorskip("matplotlib")
    r = lidia("plan", "demo", "--iterations", "40", "--plot", tmp_path / "plan.png")
    assert r.exit_code == 0, r.output
    summary = [line for line in r.stdout.splitlines() if line.startswith("sun from ")]
    assert len(summary) == 8  # the plot's four suns × LIDIA and FIF, not one plan without lights
    assert {line.split(":")[0] for line in summary} == {"sun from +x", "sun from -x", "sun from +z", "sun from -z"}
    assert "no light" not in r.stderr
    ends = [line for line in r.stderr.splitlines() if re.fullmatch(r"lidia: plan --plot: plans under .* 2/2 in [\d.]+ s", line)]
    assert len(ends) == 4 and re.search(r"lidia: plan --plot: done in [\d.]+ s", r.stderr)
    assert (tmp_path / "plan.png").stat().st_size > 10_000


def test_stage_lines_print_one_line_per_stage_start_and_end():
    import io

    from lidia_cli.progress import StageLines

    out = io.StringIO()
    lines = StageLines("eval", stream=out)
    for stage, n in (("map", 1), ("views", 3)):
        for i in range(n + 1):
            lines(stage, i, n)
    lines.finish()
    got = out.getvalue().splitlines()
    assert [g.rsplit(" in ", 1)[0] for g in got] == [
        "lidia: eval: map ...", "lidia: eval: map done", "lidia: eval: views 0/3 ...", "lidia: eval: views 3/3",
        "lidia: eval: done",
    ]  # fmt: skip


def test_version_and_the_exit_code_table_in_help():
    import lidia_cli.main as cli
    from lidia_core import __version__

    r = lidia("--version")
    assert r.exit_code == 0 and r.stdout.strip() == f"lidia {__version__}"
    text = " ".join(lidia("--help").stdout.split())
    codes = {v for k, v in vars(cli).items() if k.startswith("EXIT_") and isinstance(v, int)}
    assert codes == set(range(1, 12)) - {2}
    for code in sorted(codes | {0, 2}):
        assert re.search(rf"(?<![\d.]){code} [a-z]", text.split("Exit codes:", 1)[1]), code


def test_every_option_is_described_and_flags_show_no_metavar():
    import click
    import typer.main

    def commands(cmd, path=()):
        if isinstance(cmd, click.Group):
            for name, sub in cmd.commands.items():
                yield from commands(sub, (*path, name))
        else:
            yield path, cmd

    for path, cmd in commands(typer.main.get_command(app)):
        for param in cmd.params:
            if isinstance(param, click.Option):
                assert param.help, f"lidia {' '.join(path)} {param.opts[0]} has no help"
        text = lidia(*path, "--help").stdout
        flags = [p.opts[0] for p in cmd.params if isinstance(p, click.Option) and p.is_flag]
        for flag in flags:
            line = next(ln for ln in text.splitlines() if re.search(rf"\s{re.escape(flag)}\s", ln))
            assert "<bool>" not in line, line
    name_help = lidia("ingest", "points", "--help").stdout
    assert "[a-z0-9][a-z0-9_-]{0,63}" in name_help
    assert "200,000" in lidia("best-view", "--help").stdout
    assert lidia("best-view", "demo", "--position", "1,2,3", "--directions", "200001").exit_code == 2


def test_score_poses_from_colmap_scores_each_registered_image(tmp_path):
    text = EXAMPLES / "colmap" / "text"
    root = tmp_path / "store"
    r = lidia("ingest", "colmap", text, "--mesh", EXAMPLES / "craft.ply", "--name", "lab", "--store", root)
    assert r.exit_code == 0, r.output
    r = lidia("score", "lab", "--poses-from-colmap", text, "--lights", EXAMPLES / "lights.json", "--store", root,
              "--json")  # fmt: skip
    assert r.exit_code == 0, r.output
    results = json.loads(r.stdout)["results"]
    # images.txt, read here by hand: a pose line, then a line of (x, y, point3D_id) observations per image
    rows = [ln for ln in (text / "images.txt").read_text().splitlines() if not ln.startswith("#")]
    observed = [len(rows[k + 1].split()) // 3 for k in range(0, len(rows), 2)]
    assert len(results) == len(observed) == 12
    # every landmark an image observes is one the model sees from that pose: in view and not occluded
    assert [p["n_geo"] for p in results] == observed
    assert "12 registered images" in r.stderr
    r = lidia("score", "lab", "--store", root)
    assert r.exit_code == EXIT_INVALID_INPUT and "exactly one of --poses" in r.stderr


def test_plan_out_writes_a_nav_msgs_path_and_a_csv_of_the_same_poses(tmp_path):
    from lidia_core.geometry import invert_pose, quat_wxyz_to_matrix

    args = ("plan", "demo", "--iterations", "200", "--lights", EXAMPLES / "lights.json")
    r = lidia(*args, "--json", "--out", tmp_path / "path.json")
    assert r.exit_code == 0, r.output
    plan = json.loads(r.stdout)
    doc = json.loads((tmp_path / "path.json").read_text())
    assert doc["header"]["frame_id"] == "map" and doc["found"] is True and doc["cost"] == plan["cost"]
    assert [p["header"]["seq"] for p in doc["poses"]] == list(range(len(plan["nodes"])))
    for stamped, node in zip(doc["poses"], plan["nodes"]):
        o, pos = stamped["pose"]["orientation"], stamped["pose"]["position"]
        T_wc = np.eye(4)
        T_wc[:3, :3] = quat_wxyz_to_matrix([o["w"], o["x"], o["y"], o["z"]])
        T_wc[:3, 3] = [pos["x"], pos["y"], pos["z"]]
        np.testing.assert_allclose(invert_pose(T_wc[None])[0], node["T_cw"], atol=1e-9)  # ROS pose = T_cw⁻¹
        assert stamped["quality"] == node["quality"]
    assert lidia(*args, "--out", tmp_path / "path.csv").exit_code == 0
    rows = (tmp_path / "path.csv").read_text().splitlines()
    assert rows[0] == "x,y,z,qx,qy,qz,qw,quality" and len(rows) == len(doc["poses"]) + 1
    first = [float(v) for v in rows[1].split(",")]
    p0 = doc["poses"][0]["pose"]
    assert first[:3] == [p0["position"][k] for k in "xyz"] and first[7] == doc["poses"][0]["quality"]
    r = lidia(*args, "--out", tmp_path / "path.txt")
    assert r.exit_code == EXIT_INVALID_INPUT and "--out" in r.stderr


def test_ingest_off_a_terminal_logs_one_line_per_stage(tmp_path):
    r = lidia("ingest", "points", EXAMPLES / "landmarks.csv", "--camera", EXAMPLES / "camera.json", "--mesh",
              EXAMPLES / "craft.ply", "--name", "craft", "--store", tmp_path)  # fmt: skip
    assert r.exit_code == 0, r.output
    stages = re.findall(r"lidia: ingest: (.+?) done in [\d.]+ s", r.stderr)
    assert stages == ["reading the landmarks", "reading the mesh", "consistency check and normals", "writing the map"]
    assert re.search(r"lidia: ingest: done in [\d.]+ s", r.stderr) and r.stdout.startswith("ingested 'craft'")
