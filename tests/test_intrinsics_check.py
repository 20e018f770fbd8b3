"""``benchmarks/intrinsics_check.py``: epipolar distances under a change of intrinsics, and the
fit that finds a principal point slipped in a dataset's preparation."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from stdloc.cameras import Camera
from stdloc.geometry import look_at, project_points

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "intrinsics_check.py"


@pytest.fixture(scope="module")
def check():
    spec = importlib.util.spec_from_file_location("intrinsics_check", _PATH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _scene(slip: tuple[float, float], noise_px: float = 0.05, seed: int = 0):
    """Four cameras round a point cloud, their matches projected with the true intrinsics
    (plus noise), and the cameras as a dataset would give them: principal point off by
    ``slip`` px."""
    rng = np.random.default_rng(seed)
    points = rng.uniform(-1.0, 1.0, (3000, 3))  # [P, 3]
    true, given = [], []
    for k in range(4):
        a = np.radians(-45 + 30 * k)
        eye = np.array([4 * np.sin(a), -4 * np.cos(a), 0.5 * (k % 2)])
        cam = Camera.from_params(500, 505, 320.3, 241.1, 640, 480, look_at(eye, [0, 0, 0]))
        true.append(cam)
        given.append(Camera.from_params(cam.fx, cam.fy, cam.cx + slip[0], cam.cy + slip[1],
                                        640, 480, cam.w2c))
    pixels = [np.asarray(project_points(points, c.K, c.w2c)[0]) + rng.normal(0, noise_px, (3000, 2))
              for c in true]
    matches = [(i, j, pixels[i], pixels[j]) for i, j in ((0, 1), (1, 2), (2, 3), (0, 2))]
    return given, matches


def test_true_intrinsics_fit_the_matches_and_a_slip_does_not(check):
    cams, matches = _scene((0.0, 0.0))
    given = check.distances(cams, matches, np.zeros(5))
    assert np.median(given) < 0.06  # the noise only
    slipped = check.distances(cams, matches, np.array([0.5, 0.5, 0, 0, 0]))
    assert np.median(slipped) > 1.3 * np.median(given)  # 1.45x measured
    assert np.abs(check.best_fit(cams, matches)[:2]).max() < 0.05


def test_the_fit_finds_a_principal_point_scaled_in_the_wrong_convention(check):
    # a 3x downscale with K scaled as if pixel centres were at integers: +1/3 px too far
    cams, matches = _scene((1 / 3, 1 / 3))
    before = np.median(check.distances(cams, matches, np.zeros(5)))
    best = check.best_fit(cams, matches)
    assert best[:2] == pytest.approx([-1 / 3, -1 / 3], abs=0.05)
    assert np.median(check.distances(cams, matches, best)) < 0.9 * before  # 0.81x measured
