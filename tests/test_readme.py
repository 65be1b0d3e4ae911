"""The README stays true: its two commands, and its wire-format example parses and means what it says."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from lidia_service.schemas import QualityRequest, parse_model, poses_to_T_cw

README = (Path(__file__).resolve().parents[1] / "README.md").read_text()


def test_readme_opens_with_the_demo_and_test_commands():
    first_block = README.split("```bash", 1)[1].split("```", 1)[0]
    commands = [line for line in first_block.splitlines() if line.strip() and not line.startswith("#")]
    assert commands[0].endswith("lidia demo") and "pip install -e ." in commands[0]
    assert "pytest" in commands[1] and '-c constraints.txt -e ".[test,eval,view]"' in commands[1]
    ci = (Path(__file__).resolve().parents[1] / ".ci" / "run").read_text()
    assert '-c constraints.txt -e ".[test,eval,view]"' in ci and "pytest" in ci


def test_readme_wire_example_is_one_pose_in_three_forms():
    block = re.search(r"```json\n(\{\n  \"poses\".*?)```", README, re.S).group(1)
    request = parse_model(QualityRequest, json.loads(block), "README")
    T = poses_to_T_cw(request.poses, request.camera_frame)
    np.testing.assert_allclose(T[1], T[0], atol=1e-12)
    np.testing.assert_allclose(T[2], T[0], atol=1e-12)
    np.testing.assert_allclose(-T[0, :3, :3].T @ T[0, :3, 3], [14.0, 0.0, 4.0], atol=1e-12)
    np.testing.assert_allclose(T[0, 2, :3], [-1.0, 0.0, 0.0], atol=1e-12)  # looking along -x
