"""``stdloc view``: the scene it serves on a loopback port, colours by error, errors."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
import torch

from stdloc.gaussians import SH_C0, FeatureGaussians
from stdloc.geometry import rotmat_to_quat
from stdloc.service.serve import free_loopback_port
from stdloc.viewer import build_scene, error_colors, query_rows, serve, splat_arrays


def _rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``v`` turned by the unit quaternion ``q = (w, x, y, z)``: the vector part of q v q*."""
    def mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return np.array([a[0] * b[0] - a[1:] @ b[1:],
                         *(a[0] * b[1:] + b[0] * a[1:] + np.cross(a[1:], b[1:]))])

    conj = q * np.array([1.0, -1.0, -1.0, -1.0])
    return mul(mul(q, np.array([0.0, *v])), conj)[1:]


def test_splat_arrays_are_3dgs_covariances_colours_and_the_most_opaque() -> None:
    g = torch.Generator().manual_seed(0)
    n = 50
    quats = torch.randn(n, 4, generator=g)
    log_scales = torch.randn(n, 3, generator=g) - 2
    logits = torch.linspace(-3, 3, n)
    sh = torch.randn(n, 1, 3, generator=g)
    gs = FeatureGaussians(torch.randn(n, 3, generator=g), quats, log_scales, logits, sh,
                          torch.randn(n, 4, generator=g))
    arrays = splat_arrays(gs)
    q = quats[7].numpy().astype(np.float64)
    q /= np.linalg.norm(q)
    # the rotation's columns: each basis vector turned by q v q* (Hamilton product)
    R = np.stack([_rotate(q, e) for e in np.eye(3)], 1)
    S = np.diag(np.exp(log_scales[7].numpy()))
    np.testing.assert_allclose(arrays["covariances"][7], R @ S @ S @ R.T, rtol=1e-4,
                               atol=1e-7)
    np.testing.assert_allclose(arrays["rgbs"][7],
                               np.clip(sh[7, 0].numpy() * SH_C0 + 0.5, 0, 1), rtol=1e-6)
    assert arrays["opacities"].shape == (n, 1)
    top = splat_arrays(gs, max_splats=10)
    # the 10 most opaque are the last 10 (opacity logits increase), in their order
    np.testing.assert_allclose(top["centers"], gs.means[-10:].numpy())
    assert top["covariances"].shape == (10, 3, 3)


def test_error_colours_go_green_to_red_and_grey_for_failures() -> None:
    c = error_colors(np.array([0.0, 0.05, 1.0, np.inf]), np.array([0.0, 0.0, 0.0, 0.0]),
                     t_bad=0.1)
    assert tuple(c[0]) == (0, 255, 40)  # exact: green
    assert 120 <= c[1][0] <= 135 and 120 <= c[1][1] <= 135  # half way
    assert tuple(c[2]) == (255, 0, 40)  # beyond t_bad: red
    assert tuple(c[3]) == (90, 90, 90)  # failed: grey
    # rotation counts too: 5 deg is red at any translation
    assert tuple(error_colors(np.array([0.0]), np.array([5.0]), t_bad=0.1)[0]) == (255, 0, 40)


def test_eval_folder_errors_are_specific(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match=r"queries.json not found: --eval takes"):
        query_rows(tmp_path)
    (tmp_path / "queries.json").write_text(json.dumps([{"name": "a", "pose": None}]))
    (tmp_path / "summary.json").write_text(json.dumps({"scene_radius": 2.5}))
    assert query_rows(tmp_path) == ([{"name": "a", "pose": None}], 2.5)


@pytest.fixture(scope="module")
def evaluation(small_map: Path, small_room: Path, queries, localizer,
               tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An evaluation folder of four queries of the small map."""
    from stdloc.evaluate import evaluate_queries, write_evaluation

    rows, summary = evaluate_queries(localizer, queries[:4], progress=False)
    return write_evaluation(tmp_path_factory.mktemp("viewer_eval"), rows, summary)


def test_viewer_serves_the_map_cameras_and_queries(small_map: Path, small_room: Path,
                                                   evaluation: Path, queries) -> None:
    """Started on a loopback port: the page is served and the scene holds the splats,
    landmarks, 60 mapping frustums and each query at its GT and estimated pose."""
    import viser

    from stdloc.data import load_dataset
    from stdloc.landmarks import load_landmarks
    from stdloc.mapdir import load_map

    port = free_loopback_port()
    server = viser.ViserServer(host="127.0.0.1", port=port, verbose=False)
    try:
        scene = load_dataset(small_room)
        loaded = load_map(small_map)
        lms = load_landmarks(small_map / "landmarks.npz").positions
        rec = build_scene(server, loaded.gaussians, scene, landmarks=lms, eval_dir=evaluation,
                          max_splats=5000)
        page = httpx.get(f"http://127.0.0.1:{port}/", timeout=10)
        assert page.status_code == 200 and "<html" in page.text.lower()
        assert rec.num_splats == 5000 and rec.num_landmarks == len(lms) > 100
        assert rec.handles["/map/splats"] is not None
        # mapping frustums at the mapping cameras' centres, oriented camera-to-world
        train = scene.split("train")
        assert len(rec.mapping_centers) == len(train) == 60
        w2c = train[3].camera.w2c
        np.testing.assert_allclose(rec.mapping_centers[3], -w2c[:3, :3].T @ w2c[:3, 3],
                                   atol=1e-9)
        handle = rec.handles["/mapping/0003"]
        np.testing.assert_allclose(handle.position, rec.mapping_centers[3], atol=1e-5)
        np.testing.assert_allclose(handle.wxyz, rotmat_to_quat(w2c[:3, :3].T), atol=1e-5)
        # queries: GT frustum at the GT centre, the estimate within the evaluation's error
        rows = json.loads((evaluation / "queries.json").read_text())
        assert [q["name"] for q in rec.queries] == [r["name"] for r in rows]
        for q, r, frame in zip(rec.queries, rows, queries[:4], strict=True):
            gt = frame.camera.w2c
            np.testing.assert_allclose(q["gt_center"], -gt[:3, :3].T @ gt[:3, 3], atol=1e-9)
            assert r["success"] and q["est_center"] is not None
            offset = float(np.linalg.norm(q["est_center"] - q["gt_center"]))
            assert offset == pytest.approx(r["dense_translation_error"], rel=1e-6, abs=1e-9)
            assert q["color"][1] > q["color"][0]  # well localized: more green than red
        assert sum(k.startswith("/queries/") for k in rec.handles) == 8
        # a click fills the side panel with the query's numbers and its image
        from stdloc.viewer import _show_query

        panel = {"text": server.gui.add_markdown(""),
                 "image": server.gui.add_image(np.zeros((4, 4, 3), np.uint8))}
        _show_query(server, panel, rec.queries[1], Path(queries[1].image_path))
        assert rec.queries[1]["name"] in panel["text"].content
        assert f"dense_translation_error: {rows[1]['dense_translation_error']:.4g}" in (
            panel["text"].content)
        assert panel["image"].image.shape == (120, 160, 3)
    finally:
        server.stop()


def test_serve_loads_the_dataset_from_the_map_and_stops(small_map: Path) -> None:
    port = free_loopback_port()
    result = {}

    def run() -> None:
        result["rec"] = serve(small_map, port=port, max_splats=2000, seconds=4.0)

    thread = threading.Thread(target=run)
    thread.start()
    deadline = time.monotonic() + 60
    status = None
    while time.monotonic() < deadline and status != 200:
        try:
            status = httpx.get(f"http://127.0.0.1:{port}/", timeout=2).status_code
        except httpx.HTTPError:
            time.sleep(0.3)
    thread.join(timeout=60)
    assert status == 200 and not thread.is_alive()
    rec = result["rec"]
    assert rec.num_splats == 2000 and len(rec.mapping_centers) == 60 and rec.queries == []


def test_cli_view_needs_the_dataset_for_an_evaluation(small_map: Path, evaluation: Path,
                                                      tmp_path: Path) -> None:
    """A map whose recorded dataset is gone cannot show an evaluation: a clear error."""
    import shutil

    from stdloc.cli import main

    moved = tmp_path / "map"
    shutil.copytree(small_map, moved)
    meta = json.loads((moved / "map.json").read_text())
    meta["scene"]["root"] = str(tmp_path / "gone")
    (moved / "map.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"an evaluation needs the dataset \(--data\)"):
        serve(moved, eval_dir=evaluation, port=free_loopback_port(), seconds=0.1)
    assert main(["view", str(moved), "--eval", str(evaluation), "--port",
                 str(free_loopback_port())]) == 2
