"""Chunked maps (``stdloc map --chunks``): the plan, routing each room's queries to its chunk,
accuracy per room, the same map on Ray as in sequence, resuming, and serving a chunked map."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from stdloc.chunkmap import read_chunk_plan
from stdloc.cli import main
from stdloc.data import load_dataset
from stdloc.data.synthetic import SyntheticConfig, generate
from stdloc.data.synthetic.building import room_of
from stdloc.geometry import pose_errors
from stdloc.localize import ChunkedLocalizer, LocalizerConfig, RoutingConfig, open_localizer
from stdloc.mapdir import MapFormatError
from stdloc.mapping.chunks import (
    ChunkConfig,
    camera_centres,
    chunk_config_from_setting,
    plan_chunks,
)

#: Two rooms side by side, 50 mapping views and 8 queries each (and the door's walks).
BUILDING = SyntheticConfig(seed=3, num_train=110, num_test=16, num_points=4000, rooms=(1, 2))
#: A short schedule: every chunk trains 150 steps (about 15 s each on two cores).
#: the chunked maps' settings: cpu-quick's schedule cut to 150 steps (the thresholds below
#: were measured on it)
MAP_ARGS = ["--preset", "cpu-quick", "--set", "steps=150", "--chunks", "2", "--threads", "1",
            "--no-progress"]


@pytest.fixture(scope="module")
def building(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return generate(tmp_path_factory.mktemp("building") / "data", BUILDING)


@pytest.fixture(scope="module")
def chunked_map(building: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("chunked") / "map"
    assert main(["map", str(building), str(out), *MAP_ARGS]) == 0
    return out


def _room_of_chunks(plan, scene) -> list[int]:
    """The room most of each chunk's core views stand in."""
    by_name = {f.name: f for f in scene.split("train")}
    rooms = []
    for c in plan.chunks:
        core = [by_name[n] for n in c.views[:c.core_views]]
        rooms.append(int(np.bincount(room_of(BUILDING, camera_centres(core)[:, :2])).argmax()))
    return rooms


def test_the_plan_splits_by_room_with_the_doors_in_both(building: Path) -> None:
    scene = load_dataset(building)
    frames = scene.split("train")
    plan = plan_chunks(frames, ChunkConfig(num_chunks=2), {})
    assert plan_chunks(frames, ChunkConfig(num_chunks=2), {}) == plan  # deterministic
    assert _room_of_chunks(plan, scene) == [0, 1]  # ordered by x: the left room first
    views = [set(c.views) for c in plan.chunks]
    assert views[0] | views[1] == {f.name for f in frames}
    shared = views[0] & views[1]
    assert 0 < len(shared) < 0.3 * len(frames), len(shared)  # an overlap, not a copy
    centres = {f.name: c for f, c in zip(frames, camera_centres(frames), strict=True)}
    # the shared views stand near the wall between the rooms (x = 0), within a metre
    assert max(abs(centres[n][0]) for n in shared) < 1.0
    # auto: one chunk per views_per_chunk views
    assert len(plan_chunks(frames, ChunkConfig(views_per_chunk=40), {}).chunks) == 3
    assert len(plan_chunks(frames, ChunkConfig(), {}).chunks) == 1


def test_a_plan_without_the_depth_cap_is_the_same_plan_once_written(building: Path,
                                                                    tmp_path: Path) -> None:
    """``max_depth_ratio = inf`` (TOML's off switch) is written as null: a resumed build
    compares the plans as written."""
    from stdloc.chunkmap import write_chunk_plan

    frames = load_dataset(building).split("train")
    settings = {"chunks": {"num_chunks": 2, "max_depth_ratio": float("inf")}}
    plan = plan_chunks(frames, chunk_config_from_setting(settings["chunks"]), settings)
    write_chunk_plan(tmp_path, plan)
    written = read_chunk_plan(tmp_path, complete=False)
    assert written.config["max_depth_ratio"] is None
    assert written.same_plan(plan) and plan.same_plan(written)
    assert not written.same_plan(plan_chunks(frames, ChunkConfig(num_chunks=2), settings))


def test_a_chunk_takes_the_points_its_views_see_not_those_behind_walls(building: Path) -> None:
    from stdloc.data.synthetic import SyntheticRoom
    from stdloc.mapping.chunks import chunk_scene

    scene = load_dataset(building)
    plan = plan_chunks(scene.split("train"), ChunkConfig(num_chunks=2), {})
    truth = SyntheticRoom.from_config(BUILDING)
    xyz = scene.points.xyz
    # the ray caster's truth for points off the boxes' faces (a point on a face reads as
    # hidden by its own box there): the floor, ceiling and outer walls, behind the walls
    on_box = np.zeros(len(xyz), dtype=bool)
    for lo, hi in truth.boxes:
        q = np.maximum(lo - xyz, xyz - hi)
        on_box |= np.abs(np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(1), 0.0)
                         ) < 1e-6
    for chunk in plan.chunks:
        kept = chunk_scene(scene, chunk).points
        kept_set = {tuple(p) for p in kept.xyz}
        is_kept = np.array([tuple(p) in kept_set for p in xyz])
        views = [f for f in scene.split("train") if f.name in set(chunk.views)]
        seen = truth._seen(xyz, [f.camera for f in views])
        assert not (seen & ~is_kept).any()  # nothing a view sees is lost
        assert np.mean(is_kept[~on_box] == seen[~on_box]) > 0.98
        assert (~seen[~on_box]).sum() > 0.1 * (~on_box).sum()  # there were points to drop


@pytest.mark.parametrize("depth", [True, False], ids=["depth", "no-depth"])
def test_the_point_grid_keeps_what_testing_every_point_keeps(building: Path,
                                                             depth: bool) -> None:
    """A chunk's points come from the grid cells its frusta meet; that must keep exactly the
    points a test of every point against every view keeps, while testing far fewer."""
    import dataclasses

    from stdloc.mapping.chunks import _depth_limit, _PointGrid, _points_seen, _reach, _visible

    scene = load_dataset(building)
    frames = scene.split("train")[::4]
    if not depth:
        frames = [dataclasses.replace(f, depth_path=None) for f in frames]
    xyz = scene.points.xyz  # [N, 3]
    every = np.zeros(len(xyz), dtype=bool)
    for f in frames:
        every[_visible(xyz, f, _depth_limit(f), np.arange(len(xyz)))] = True
    kept = _points_seen(scene.points, frames)
    np.testing.assert_array_equal(kept.xyz, xyz[every])
    np.testing.assert_array_equal(kept.rgb, scene.points.rgb[every])
    grid = _PointGrid(xyz)
    tested = sum(len(grid.candidates(f, _reach(f, _depth_limit(f)))) for f in frames)
    assert tested < 0.6 * len(frames) * len(xyz)


def test_a_depth_cap_keeps_the_near_points_each_view_sees(building: Path) -> None:
    """``max_depth_ratio`` keeps what a test of every point within each view's capped depth
    keeps: a subset of the uncapped points that loses the far ones, and every point seen
    nearer than the cap."""
    from stdloc.mapping.chunks import _depth_cap, _depth_limit, _points_seen, _visible

    scene = load_dataset(building)
    frames = scene.split("train")[::4]
    xyz = scene.points.xyz  # [N, 3]
    ratio = 1.5
    every = np.zeros(len(xyz), dtype=bool)
    near = np.zeros(len(xyz), dtype=bool)
    for f in frames:
        limit = _depth_limit(f)
        cap = _depth_cap(limit, ratio)
        finite = limit[np.isfinite(limit)]
        assert cap == pytest.approx(ratio * np.median(finite))
        every[_visible(xyz, f, limit, np.arange(len(xyz)), cap)] = True
        seen = _visible(xyz, f, limit, np.arange(len(xyz)))
        z = (xyz[seen] @ f.camera.w2c[:3, :3].T + f.camera.w2c[:3, 3])[:, 2]
        near[seen[z <= cap]] = True
    np.testing.assert_array_equal(every, near)
    capped = _points_seen(scene.points, frames, ratio)
    np.testing.assert_array_equal(capped.xyz, xyz[every])
    uncapped = _points_seen(scene.points, frames)
    assert 0.3 * len(uncapped.xyz) < len(capped.xyz) < 0.95 * len(uncapped.xyz)
    with pytest.raises(ValueError, match="max_depth_ratio"):
        ChunkConfig(max_depth_ratio=0.0)


def test_far_points_are_thinned_rather_than_dropped(building: Path) -> None:
    """``far_point_stride`` keeps what the cap keeps, plus every k-th point (by index) that
    a view sees only beyond the cap: the points of a test of every point, no more."""
    from stdloc.mapping.chunks import _depth_cap, _depth_limit, _points_seen, _visible

    scene = load_dataset(building)
    frames = scene.split("train")[::4]
    xyz = scene.points.xyz  # [N, 3]
    ratio, stride = 1.5, 3
    near = np.zeros(len(xyz), dtype=bool)
    anywhere = np.zeros(len(xyz), dtype=bool)
    for f in frames:
        limit = _depth_limit(f)
        near[_visible(xyz, f, limit, np.arange(len(xyz)), _depth_cap(limit, ratio))] = True
        anywhere[_visible(xyz, f, limit, np.arange(len(xyz)))] = True
    expected = near | (anywhere & (np.arange(len(xyz)) % stride == 0))
    assert near.sum() < expected.sum() < anywhere.sum()
    thinned = _points_seen(scene.points, frames, ratio, stride)
    np.testing.assert_array_equal(thinned.xyz, xyz[expected])
    # without a cap (None, or inf: TOML's way to turn off the default) there is nothing
    # beyond it: the stride changes nothing
    for off in (None, float("inf")):
        np.testing.assert_array_equal(_points_seen(scene.points, frames, off, stride).xyz,
                                      xyz[anywhere])
    assert (ChunkConfig().max_depth_ratio, ChunkConfig().far_point_stride) == (3.0, 4)
    with pytest.raises(ValueError, match="far_point_stride"):
        ChunkConfig(far_point_stride=0)


def test_a_depth_map_of_another_size_is_a_clear_error(building: Path, tmp_path: Path) -> None:
    import dataclasses

    from stdloc.mapping.chunks import views_scene

    scene = load_dataset(building)
    frame = scene.split("train")[0]
    bad = tmp_path / "depth.npy"
    np.save(bad, np.ones((7, 9), np.float32))
    with pytest.raises(ValueError, match=r"depth\.npy: depth map of 9x7, expected the image's"):
        views_scene(scene, [dataclasses.replace(frame, depth_path=bad)])


def test_chunk_settings_are_checked() -> None:
    assert chunk_config_from_setting(None) is None
    assert chunk_config_from_setting("auto") == ChunkConfig()
    assert chunk_config_from_setting(3) == ChunkConfig(num_chunks=3)
    assert chunk_config_from_setting({"views_per_chunk": 100}).views_per_chunk == 100
    with pytest.raises(ValueError, match="overlap"):
        chunk_config_from_setting({"overlap": -1.0})
    with pytest.raises(ValueError, match="unknown chunks setting keys"):
        chunk_config_from_setting({"size": 3})
    with pytest.raises(ValueError, match="'chunks'"):
        chunk_config_from_setting("many")


def test_each_room_is_routed_to_its_chunk_and_localized_there(chunked_map: Path,
                                                               building: Path) -> None:
    scene = load_dataset(building)
    loc = open_localizer(chunked_map)
    assert isinstance(loc, ChunkedLocalizer) and loc.num_chunks == 2
    assert loc.loaded_chunks == []  # chunks load when first routed to
    room_chunk = _room_of_chunks(loc.plan, scene)
    queries = scene.split("test")
    errors = []
    for frame in queries:
        room = int(room_of(BUILDING, camera_centres([frame])[:, :2])[0])
        if room not in room_chunk:  # a query in the doorway
            continue
        result = loc.localize(frame.image_path, frame.camera)
        assert result.chunk == loc.plan.chunks[room_chunk.index(room)].name, frame.name
        assert result.timing_ms["routing"] > 0
        errors.append(pose_errors(result.w2c, frame.camera.w2c)[1] if result.success
                      else np.inf)
    assert len(errors) >= 14
    assert np.median(errors) < 0.01, errors  # scene units (m)
    assert np.mean(np.isfinite(errors)) >= 0.9, errors
    assert loc.num_gaussians == sum(json.loads((chunked_map / c.dir / "map.json").read_text())
                                    ["stages"]["gaussians"]["num_gaussians"]
                                    for c in loc.plan.chunks)


def test_a_whitened_routing_index_routes_each_room_to_its_chunk(
        chunked_map: Path, building: Path, tmp_path: Path) -> None:
    """The routing index rebuilt with its VLAD vectors whitened (as a map of thousands of
    photos gets it) still sends each room's queries to that room's chunk, from the routing
    alone."""
    from stdloc.chunkmap import ROUTING_NPZ, save_routing
    from stdloc.localize.query import as_image
    from stdloc.mapping.chunks import build_routing

    out = tmp_path / "map"
    shutil.copytree(chunked_map, out)
    plan = read_chunk_plan(out)
    raw = open_localizer(out).routing
    photos = len(raw.chunk)
    save_routing(build_routing(out, plan, 128, 0, whitened_dims=photos // 4), out / ROUTING_NPZ)
    loc = open_localizer(out)
    assert loc.routing.index.index.d == raw.index.index.d  # the VLAD vector goes in
    assert "PreTransform" in type(loc.routing.index.index).__name__
    scene = load_dataset(building)
    room_chunk = _room_of_chunks(loc.plan, scene)
    routed = 0
    for frame in scene.split("test"):
        room = int(room_of(BUILDING, camera_centres([frame])[:, :2])[0])
        if room in room_chunk:
            order = loc.route(as_image(frame.image_path), frame.camera).order
            assert order[0] == room_chunk.index(room), frame.name
            routed += 1
    assert routed >= 14 and loc.loaded_chunks == []


def test_equal_scores_go_first_to_the_chunk_that_owns_the_photo(chunked_map: Path) -> None:
    """A photo in two chunks' overlap scores both alike: the chunk holding it among its own
    views is tried first (it maps the photo's surroundings whole)."""
    loc = open_localizer(chunked_map)
    high = loc.routing.match_scale  # scores every chunk is tried at
    assert list(loc._ranked(np.array([high, high]), np.array([False, True]))) == [1, 0]
    assert list(loc._ranked(np.array([high, high]), np.array([True, False]))) == [0, 1]
    assert list(loc._ranked(np.array([high + 1, high]), np.array([False, True]))) == [0, 1]
    assert list(loc._ranked(np.array([high, 0.0]), np.array([False, True]))) == [0]


def test_the_chunk_reuses_the_routing_keypoints(chunked_map: Path, building: Path,
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    import stdloc.localize.chunked as chunked_module
    import stdloc.localize.localizer as localizer_module
    from stdloc.localize.query import RoutedQuery, as_image

    frame = load_dataset(building).split("test")[0]
    loc = open_localizer(chunked_map)
    calls = []
    for module in (chunked_module, localizer_module):
        original = module.detect_and_describe
        monkeypatch.setattr(module, "detect_and_describe",
                            lambda *a, _f=original, _m=module.__name__, **k:
                            calls.append(_m) or _f(*a, **k))
    result = loc.localize(frame.image_path, frame.camera)
    assert result.success and result.photo is not None and result.photo.success
    assert calls == ["stdloc.localize.chunked"]  # routing detected; the chunk did not again
    routing = loc.route(as_image(frame.image_path), frame.camera)
    calls.clear()
    best = int(routing.order[0])
    alone = loc.chunk(best).localize(frame.image_path, frame.camera,
                                     routed=RoutedQuery(photos=routing.photos[best]))
    assert calls == ["stdloc.localize.localizer"]
    np.testing.assert_allclose(alone.w2c, result.w2c, atol=1e-9)


def test_a_chunk_starts_from_the_routed_photos(chunked_map: Path, building: Path,
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    """RoutingConfig.photos_first: the routed photos, then the photos nearest their pose,
    verified before any sparse stage; each photo is matched once per query."""
    from stdloc.photodb import PhotoDatabase

    reads = []
    original = PhotoDatabase.photo
    monkeypatch.setattr(PhotoDatabase, "photo", lambda self, f: reads.append(f) or original(
        self, f))
    frames = load_dataset(building).split("test")[:6]
    first = open_localizer(chunked_map)
    from_photos = 0
    for frame in frames:
        reads.clear()
        result = first.localize(frame.image_path, frame.camera)
        assert len(reads) == len(set(reads)) > 0  # a later pass reused the matches
        if result.success and result.sparse is None:  # the routed photos' pose, verified
            from_photos += 1
            assert result.timing_ms["sparse_pnp"] == 0.0
            assert result.photo is not None and result.photo.retrieval == "pose"
            assert pose_errors(result.w2c, frame.camera.w2c)[1] < 0.01
    assert from_photos >= 4
    sparse_first = open_localizer(chunked_map, LocalizerConfig(
        routing=RoutingConfig(photos_first=False)))
    result = sparse_first.localize(frames[0].image_path, frames[0].camera)
    assert result.success and result.sparse is not None


def test_tracking_takes_the_chunk_nearest_the_prior(chunked_map: Path, building: Path) -> None:
    from stdloc.geometry import perturb_pose

    scene = load_dataset(building)
    loc = open_localizer(chunked_map, LocalizerConfig(routing=RoutingConfig(max_chunks=1)))
    frame = scene.split("test")[0]
    prior = perturb_pose(frame.camera.w2c, 0.03, 2.0, np.random.default_rng(0))
    result = loc.localize(frame.image_path, frame.camera, prior_w2c=prior)
    assert result.success and result.mode == "tracking"
    centre = camera_centres([frame])[0]
    nearest = int(np.argmin(np.linalg.norm(loc.plan.centers - centre, axis=1)))
    assert result.chunk == loc.plan.chunks[nearest].name
    assert pose_errors(result.w2c, frame.camera.w2c)[1] < 0.01


def test_memory_holds_at_most_max_loaded_chunks(chunked_map: Path, building: Path) -> None:
    loc = open_localizer(chunked_map, LocalizerConfig(routing=RoutingConfig(max_loaded=1)))
    for i in (0, 1, 0):
        loc.chunk(i)
        assert loc.loaded_chunks == [loc.plan.chunks[i].name]


def _digests(map_dir: Path) -> dict[str, str]:
    return {str(p.relative_to(map_dir)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(map_dir.rglob("gaussians.ply"))}


def test_ray_builds_the_same_chunks_as_the_sequential_run(chunked_map: Path, building: Path,
                                                          tmp_path: Path) -> None:
    pytest.importorskip("ray")
    out = tmp_path / "ray"
    assert main(["map", str(building), str(out), *MAP_ARGS, "--ray", "--ray-cpus", "2"]) == 0
    assert read_chunk_plan(out).chunks == read_chunk_plan(chunked_map).chunks
    ray_digests = _digests(out)
    assert len(ray_digests) == 2 and ray_digests == _digests(chunked_map)


def test_an_interrupted_build_resumes_and_another_plan_is_refused(
        chunked_map: Path, building: Path, tmp_path: Path,
        caplog: pytest.LogCaptureFixture) -> None:
    out = tmp_path / "map"
    shutil.copytree(chunked_map, out)
    plan = json.loads((out / "chunks.json").read_text())
    plan["status"] = "building"  # as a build stopped while mapping chunk-001
    (out / "chunks.json").write_text(json.dumps(plan))
    shutil.rmtree(out / "chunks" / "chunk-001")
    (out / "routing.npz").unlink()
    with pytest.raises(MapFormatError, match="not complete"):
        open_localizer(out)
    # a plan written before the routing's settings changed (or before a field existed)
    plan = json.loads((out / "chunks.json").read_text())
    plan["config"]["retrieval_words"] = 32
    del plan["config"]["retrieval_dims"]
    (out / "chunks.json").write_text(json.dumps(plan))
    assert main(["map", str(building), str(out), *MAP_ARGS]) == 0
    assert read_chunk_plan(out).config == ChunkConfig(num_chunks=2).to_dict()
    assert _digests(out) == _digests(chunked_map)  # chunk-000 reused, chunk-001 rebuilt
    assert isinstance(open_localizer(out), ChunkedLocalizer)
    assert main(["map", str(building), str(out), "--preset", "cpu-quick", "--set", "steps=150",
                 "--chunks", "3", "--no-progress"]) == 2
    assert "holds another plan" in caplog.text and "--force" in caplog.text
    # a plan written before the far points were thinned by default was built without it
    plan = json.loads((out / "chunks.json").read_text())
    for key in ("max_depth_ratio", "far_point_stride"):
        del plan["config"][key]
    (out / "chunks.json").write_text(json.dumps(plan))
    caplog.clear()
    assert main(["map", str(building), str(out), *MAP_ARGS]) == 2
    assert "holds another plan" in caplog.text
    with pytest.raises(MapFormatError, match="chunked map"):
        from stdloc.mapdir import read_map_json

        read_map_json(out)


def test_a_chunked_map_through_the_service(chunked_map: Path, building: Path) -> None:
    pytest.importorskip("fastapi")
    from fastapi.testclient import TestClient

    from stdloc.service.app import create_app

    frame = load_dataset(building).split("test")[3]
    cam = frame.camera
    app = create_app({"building": open_localizer(chunked_map)})
    with TestClient(app) as http:
        info = http.get("/v1/maps").json()["maps"][0]
        r = http.post("/v1/maps/building/localize",
                      data={"intrinsics": json.dumps({"fx": cam.fx, "fy": cam.fy, "cx": cam.cx,
                                                      "cy": cam.cy})},
                      files={"image": ("q.png", Path(frame.image_path).read_bytes())})
    assert info["tracking"] and info["num_gaussians"] > 0
    out = r.json()
    assert r.status_code == 200 and out["success"], r.text
    assert out["chunk"].startswith("chunk-")
    assert pose_errors(np.asarray(out["w2c"]), frame.camera.w2c)[1] < 0.01


def test_bench_takes_a_chunked_map_as_one_map(chunked_map: Path, building: Path,
                                              tmp_path: Path) -> None:
    recipe = tmp_path / "chunked.toml"
    recipe.write_text(f"""[bench]
name = "chunked"
threads = 2

[[scenes]]
name = "building"
path = "{building}"
map_dir = "{chunked_map}"
max_queries = 6

[[methods]]
name = "stdloc"
""")
    out = tmp_path / "bench"
    assert main(["bench", str(recipe), "--output", str(out), "--no-progress"]) == 0
    (row,) = json.loads((out / "summary.json").read_text())["rows"]
    # the bench's rows come from the chunked localizer (its accuracy: the routing test above)
    assert row["num_queries"] == 6 and row["success_rate"] >= 5 / 6, row
    assert row["map_mb"] > 0 and row["mapping_s"] > 0


def test_routing_reads_a_shortlist_of_photos_whatever_the_chunks(
        chunked_map: Path, building: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Routing ranks at most ``shortlist`` photos of all chunks (counted reads, not time)."""
    from stdloc.localize.query import as_image
    from stdloc.photodb import PhotoDatabase

    reads = []
    original = PhotoDatabase.retrieval_descriptors
    monkeypatch.setattr(PhotoDatabase, "retrieval_descriptors",
                        lambda self, f: reads.append(f) or original(self, f))
    frame = load_dataset(building).split("test")[0]
    for shortlist in (3, 8):
        reads.clear()
        loc = open_localizer(chunked_map, LocalizerConfig(
            routing=RoutingConfig(shortlist=shortlist)))
        loc.route(as_image(frame.image_path), frame.camera)
        assert len(reads) == shortlist
        assert loc.loaded_chunks == []  # routing loads no chunk's Gaussians


def test_junk_fails_at_the_routing_gate_without_loading_a_chunk(chunked_map: Path,
                                                                building: Path) -> None:
    frame = load_dataset(building).split("test")[0]
    cam = frame.camera
    noise = np.random.default_rng(0).integers(0, 256, (cam.height, cam.width, 3), np.uint8)
    # the synthetic rooms' textures are noise-like: uniform noise keeps 0.16-0.32 of the
    # photos' typical matches there (0.00-0.01 on real scenes), so the gate is raised here
    strict = open_localizer(chunked_map, LocalizerConfig(routing=RoutingConfig(
        min_match_ratio=0.5)))
    assert strict.routing.match_scale > 50
    result = strict.localize(noise, cam)
    assert not result.success and result.reason.startswith("routing:"), result.reason
    assert result.chunk is None and strict.loaded_chunks == []
    assert strict.localize(frame.image_path, cam).success  # a real query passes the gate
    off = open_localizer(chunked_map, LocalizerConfig(routing=RoutingConfig(
        min_match_ratio=0.0)))
    junk = off.localize(noise, cam)
    assert junk.chunk is not None  # without the gate: tried in a chunk
    # ... in one chunk only: no photo sees it well enough for a second try, nor for the
    # chunk's stages after its routed photos failed
    assert junk.reason.count("chunk-") == 1, junk.reason
    assert "the routing's matches are too few for the other stages" in junk.reason
    assert junk.sparse is None and junk.dense is None
    # ... decided on that chunk's photos alone: no chunk's map was loaded for it
    assert off.loaded_chunks == [] and junk.timing_ms["photo_refinement"] > 0
    again = open_localizer(chunked_map, LocalizerConfig(routing=RoutingConfig(
        min_match_ratio=0.0, retry_match_ratio=0.0))).localize(noise, cam)
    assert again.reason.count("chunk-") == 2, again.reason
    assert again.sparse is not None  # every stage ran


def test_the_viewer_shows_every_chunk(chunked_map: Path) -> None:
    from stdloc.viewer import map_content

    loc = open_localizer(chunked_map)
    gaussians, landmarks, meta = map_content(chunked_map)
    assert len(gaussians) == loc.num_gaussians and len(landmarks) == loc.num_landmarks
    assert meta["scene"]["root"]  # the first chunk's map.json: the dataset to draw
    few, _, _ = map_content(chunked_map, max_splats=1000)
    assert len(few) == 1000  # the most opaque 500 of each chunk


def test_concurrent_queries_give_the_sequential_poses(chunked_map: Path, building: Path) -> None:
    """A service localizes on several threads: the chunk caches are shared safely."""
    from concurrent.futures import ThreadPoolExecutor

    frames = load_dataset(building).split("test")[::4]
    loc = open_localizer(chunked_map, LocalizerConfig(routing=RoutingConfig(max_loaded=1)))
    with ThreadPoolExecutor(2) as pool:
        together = list(pool.map(lambda f: loc.localize(f.image_path, f.camera), frames))
    alone = [loc.localize(f.image_path, f.camera) for f in frames]
    for a, b in zip(together, alone, strict=True):
        assert a.success == b.success and a.chunk == b.chunk
        assert a.w2c is None or np.allclose(a.w2c, b.w2c, atol=1e-6)
