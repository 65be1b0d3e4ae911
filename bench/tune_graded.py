"""Choose the graded model's defaults on one scene and seed, and report them on another.

Usage::

    lidia eval --out eval-demo                     # the scene to tune on (seed 0)
    lidia eval --scene ../shared/data/hubble/hubble.obj --scale 0.02513 --out eval-hubble
    python bench/tune_graded.py eval-demo eval-demo eval-hubble eval-hubble

Re-scores the fidelity experiment's poses from ``results.json`` with each candidate of a small grid (no
re-rendering: the actual quality Q(P*) of each pose is already measured), keeps the candidate with the best mean
Spearman correlation over both ranges on the tuning scene, and prints it with its correlations on both scenes.
"""

from __future__ import annotations

import itertools
import json
import sys

import numpy as np
from scipy.stats import spearmanr

from lidia_core import Sun, score
from lidia_core.evaluation.experiments import DEFAULT_SUNS
from lidia_core.photometry import GradedParams
from lidia_core.store import MapStore

GRID = {
    "irradiance_threshold": (0.1, 0.25, 0.5),
    "irradiance_width": (0.05, 0.15),
    "view_threshold": (0.2, 0.35, 0.6),
    "view_width": (0.06, 0.2),
}


def load(out_dir: str, scene: str):
    results = json.loads(open(f"{out_dir}/results.json").read())
    return results, MapStore(f"{out_dir}/store").load(f"eval-{scene}")


def correlations(results: dict, stored, params: GradedParams) -> dict[str, float]:
    out = {}
    for range_name in ("database", "closer"):
        rows = [f for f in results["fidelity"] if f["range"] == range_name]
        predicted = [
            score(stored.landmarks, stored.scene, stored.camera, np.array(f["T_cw"])[None], [Sun(DEFAULT_SUNS[f["sun"]])],
                  normals=stored.normals, graded=params, perturbation="world").graded[0]
            for f in rows
        ]  # fmt: skip
        out[range_name] = float(spearmanr(predicted, [f["q_inlier"] for f in rows]).statistic)
    return out


def main(argv: list[str]) -> None:
    tune_dir, tune_scene, report_dir, report_scene = (
        argv + ["eval-demo", "demo", "eval-hubble", "hubble"][len(argv) :]
    )[:4]
    tune, report = load(tune_dir, tune_scene), load(report_dir, report_scene)
    best = None
    for values in itertools.product(*GRID.values()):
        params = GradedParams(**dict(zip(GRID, values)))
        rho = correlations(*tune, params)
        mean = float(np.mean(list(rho.values())))
        if best is None or mean > best[0]:
            best = (mean, params, rho)
    mean, params, rho = best
    print(f"best on {tune_scene} (tuned): {params}  Spearman {rho}  mean {mean:.3f}")
    print(f"same parameters on {report_scene} (not tuned on): {correlations(*report, params)}")
    print(f"current defaults {GradedParams()} on {report_scene}: {correlations(*report, GradedParams())}")


if __name__ == "__main__":
    main(sys.argv[1:])
