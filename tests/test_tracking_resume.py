"""Tracking mode (dense stage from a pose prior) and evaluations that lose no work:
resumable journals, unreadable queries as failed rows, visloc pose files."""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation

from conftest import SMALL_ROOM
from stdloc.cameras import Camera
from stdloc.cli import main
from stdloc.evaluate import Journal, evaluate_queries, write_evaluation
from stdloc.geometry import perturb_pose, pose_errors, quat_to_rotmat
from stdloc.localize import LocalizationInputError, Localizer, LocalizerConfig


def test_tracking_refines_a_perturbed_prior(localizer: Localizer, queries) -> None:
    rng = np.random.default_rng(0)
    errors = []
    for frame in queries[:6]:
        prior = perturb_pose(frame.camera.w2c, 0.05, 3.0, rng)
        res = localizer.localize(frame.image_path, frame.camera, prior_w2c=prior)
        assert res.mode == "tracking" and res.sparse is None
        assert res.success, res.reason
        assert res.timing_ms["detector"] == 0.0 and res.timing_ms["sparse_pnp"] == 0.0
        errors.append(pose_errors(res.w2c, frame.camera.w2c))
        # the answer is the refined pose, not the prior, and it is closer to the truth
        assert pose_errors(res.w2c, prior)[1] > 0.01
        # each pose beats its 5 cm / 3 deg prior: measured at most 1.64 cm / 0.58 deg over
        # the 20 queries (one map), medians 0.87-1.02 cm over three rounding variants
        assert errors[-1][1] < 0.5 * 0.05 and errors[-1][0] < 1.5, errors[-1]
        assert res.to_dict()["sparse"] is None and res.to_dict()["mode"] == "tracking"
    rot, trans = np.median(np.asarray(errors), axis=0)
    # measured medians 0.87-1.02 cm / 0.245-0.288 deg (benchmarks/rounding_spread.py)
    assert trans < 0.02 and rot < 1.0, (trans, rot)


@pytest.mark.parametrize("prior", ["facing away", "outside the room"])
def test_tracking_from_a_prior_the_map_cannot_refine_fails(localizer: Localizer, queries,
                                                           prior: str) -> None:
    """The paper's pipeline fails from a wrong prior; the photo refinement, whose photos
    retrieved by descriptors do not depend on the prior, finds the true pose instead. The
    prior itself is never the answer."""
    frame = queries[0]
    wrong = frame.camera.w2c.copy()
    if prior == "facing away":
        wrong[:3, :3] = wrong[:3, :3] @ np.diag([-1.0, 1.0, -1.0])
    else:  # 20 m back along the optical axis: the room is a speck behind its own walls
        wrong[2, 3] += 20.0
    paper = Localizer(localizer.gaussians, localizer.landmarks, localizer.detector,
                      localizer.extractor, localizer.map_longest_edge,
                      dataclasses.replace(localizer.config, photos=None))
    res = paper.localize(frame.image_path, frame.camera, prior_w2c=wrong)
    assert not res.success and res.w2c is None
    assert res.reason.startswith(("tracking:", "verification:")), res.reason
    res = localizer.localize(frame.image_path, frame.camera, prior_w2c=wrong)
    assert res.success and res.photo is not None and res.photo.success, res.reason
    rot, trans = pose_errors(res.w2c, frame.camera.w2c)
    assert trans < 0.01 and rot < 0.5, (trans, rot)


def test_tracking_input_errors(small_map: Path, localizer: Localizer, queries) -> None:
    frame = queries[0]
    with pytest.raises(ValueError, match="shape"):
        localizer.localize(frame.image_path, frame.camera, prior_w2c=np.eye(3))
    with pytest.raises(ValueError, match="rotation"):
        localizer.localize(frame.image_path, frame.camera, prior_w2c=2 * np.eye(4))
    # without a dense stage the photo refinement tracks (tests/test_fallbacks.py); without
    # both, nothing can refine a prior
    sparse_only = Localizer.from_map(small_map, LocalizerConfig(dense=None, photos=None))
    assert not sparse_only.can_track
    with pytest.raises(LocalizationInputError,
                       match="needs the dense stage or the photo refinement"):
        sparse_only.localize(frame.image_path, frame.camera, prior_w2c=frame.camera.w2c)
    with pytest.raises(LocalizationInputError, match="query image is 80x60 pixels"):
        localizer.localize(np.zeros((60, 80, 3), np.uint8), frame.camera)


def _walk(camera: Camera, steps: int, step_m: float, step_deg: float) -> list[Camera]:
    """``camera`` walking sideways by ``step_m`` and turning by ``step_deg`` per frame."""
    out = []
    for k in range(steps):
        delta = np.eye(4)
        delta[:3, :3] = Rotation.from_euler("y", k * step_deg, degrees=True).as_matrix()
        delta[0, 3] = k * step_m
        out.append(camera.with_pose(np.linalg.inv(camera.c2w @ delta)))
    return out


def test_cli_track_and_visloc_poses(small_map: Path, queries, tmp_path: Path,
                                    caplog: pytest.LogCaptureFixture) -> None:
    """``--track`` on a short walk rendered from the room (1.5 cm and 0.5 deg per frame): each
    frame's prior is the previous frame's result, and every tracked pose is closer to the
    truth than its prior."""
    from stdloc.data.synthetic import render_view
    from stdloc.geometry import rotmat_to_quat

    cams = _walk(queries[0].camera, 3, 0.015, 0.5)
    paths = []
    for k, cam in enumerate(cams):
        rgb, _ = render_view(cam, SMALL_ROOM)
        paths.append(tmp_path / f"walk{k}.png")
        Image.fromarray(np.round(rgb * 255.0).astype(np.uint8)).save(paths[-1])
    c = cams[0]
    prior = perturb_pose(c.w2c, 0.03, 2.0, np.random.default_rng(1))
    q, t = rotmat_to_quat(prior[:3, :3]), prior[:3, 3]
    poses = tmp_path / "poses.txt"
    rc = main(["localize", str(small_map), *map(str, paths),
               "--intrinsics", f"{c.fx},{c.fy},{c.cx},{c.cy}", "--prior",
               ",".join(f"{v:.12g}" for v in (*q, *t)), "--track", "--poses", str(poses),
               "--output", str(tmp_path / "out.json")])
    assert rc == 0
    out = json.loads((tmp_path / "out.json").read_text())
    assert all(r["mode"] == "tracking" and r["success"] for r in out.values())
    lines = poses.read_text().splitlines()
    assert [ln.split()[0] for ln in lines] == [p.name for p in paths]
    previous = prior
    for line, cam in zip(lines, cams, strict=True):
        v = [float(x) for x in line.split()[1:]]
        w2c = np.eye(4)
        w2c[:3, :3] = quat_to_rotmat(np.asarray(v[:4]))
        w2c[:3, 3] = v[4:]
        rot, trans = pose_errors(w2c, cam.w2c)
        prior_rot, prior_trans = pose_errors(previous, cam.w2c)
        # measured on three rounding variants (benchmarks/rounding_spread.py): the tracked
        # translation error is 0.29-0.44 of the prior's (0.79-1.15 cm from 1.96-3.00 cm);
        # rotation reaches the map's floor (0.13-0.38 deg) from 2 deg, and stays there
        assert trans < 0.6 * prior_trans, (trans, prior_trans)
        rot_bound = min(prior_rot, 1.0) if prior_rot > 1.0 else 0.7
        assert rot < rot_bound, (rot, prior_rot)
        previous = w2c
    assert main(["localize", str(small_map), str(paths[0]), "--intrinsics",
                 f"{c.fx},{c.fy},{c.cx},{c.cy}", "--track"]) == 2
    assert "--track needs --prior (the first image's pose prior)" in caplog.text


def test_unreadable_query_is_a_failed_row(localizer: Localizer, queries, tmp_path: Path
                                          ) -> None:
    bad = tmp_path / "corrupt.png"
    bad.write_bytes(Path(queries[0].image_path).read_bytes()[:300])
    frames = [dataclasses.replace(queries[0], name="corrupt.png", image_path=bad),
              dataclasses.replace(queries[1], name="missing.png",
                                  image_path=tmp_path / "missing.png"),
              queries[2]]
    rows, summary = evaluate_queries(localizer, frames, progress=False)
    assert [r["success"] for r in rows[:2]] == [False, False]
    assert "unreadable query image" in rows[0]["reason"]
    assert "unreadable query image" in rows[1]["reason"]
    assert rows[2]["success"] and math.isinf(rows[0]["sparse_translation_error"])
    assert summary["num_queries"] == 3 and summary["sparse"]["success_rate"] == pytest.approx(
        1 / 3)
    out = write_evaluation(tmp_path / "ev", rows, summary)
    assert (out / "poses.txt").read_text().split()[0] == queries[2].name


def test_journal_refuses_another_configuration_and_drops_a_torn_line(tmp_path: Path) -> None:
    path = tmp_path / "queries.jsonl"
    j = Journal(path, {"map": "a"})
    j.add({"name": "q1", "success": True, "dense_translation_error": math.inf})
    with open(path, "a") as f:
        f.write('{"name": "q2", "succ')  # killed while writing
    again = Journal(path, {"map": "a"})
    assert list(again.rows) == ["q1"] and math.isinf(again.rows["q1"]["dense_translation_error"])
    assert path.read_text().count("\n") == 2
    with pytest.raises(ValueError, match="another map or configuration"):
        Journal(path, {"map": "b"})


def _summary_without_timing(path: Path) -> dict:
    s = json.loads(path.read_text())
    s.pop("timing_ms")
    return s


def test_killed_evaluate_resumes_to_the_same_table(small_map: Path, small_room: Path,
                                                   tmp_path: Path) -> None:
    """An uninterrupted run and a run killed halfway then rerun give the same table; the
    rerun localizes only the queries the first attempt did not finish."""
    base = ["-m", "stdloc.cli", "evaluate", str(small_map), str(small_room), "--no-progress",
            "--iterations", "1", "--output"]
    full = tmp_path / "full"
    subprocess.run([sys.executable, *base, str(full)], check=True, capture_output=True)
    part = tmp_path / "part"
    journal = part / "queries.jsonl"
    proc = subprocess.Popen([sys.executable, *base, str(part)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and proc.poll() is None:
        if journal.exists() and journal.read_text().count("\n") >= 1 + 5:
            break
        time.sleep(0.05)
    proc.kill()
    proc.wait()
    assert not (part / "summary.json").exists(), "the run finished before it was killed"
    done_before = journal.read_text().count("\n") - 1
    assert 5 <= done_before < 20
    rerun = subprocess.run([sys.executable, *base, str(part)], check=True, capture_output=True,
                           text=True)
    assert f"{done_before} of 20 queries reused" in rerun.stderr, rerun.stderr[-2000:]
    assert journal.read_text().count("\n") == 1 + 20  # no query localized twice
    assert _summary_without_timing(part / "summary.json") == _summary_without_timing(
        full / "summary.json")
    assert (part / "poses.txt").read_text() == (full / "poses.txt").read_text()
