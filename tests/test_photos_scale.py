"""The photos stage and photo retrieval at scale: tracks split rather than dropped, no padding
to the longest track, retrieval through the index reading a fixed number of photos, and the
photo file memory-mapped (issue: thousands of photos on one machine)."""

from __future__ import annotations

import dataclasses
import shutil
import tracemalloc
from pathlib import Path

import faiss
import numpy as np
import pytest
import torch

from stdloc.cameras import Camera
from stdloc.features.keypoints import SparseFeatures
from stdloc.geometry import look_at
from stdloc.localize.photos import retrieve_photos
from stdloc.mapping.photos import (
    PhotoStageConfig,
    _drop_conflicts,
    _split_tracks,
    triangulate_tracks,
)
from stdloc.photodb import PhotoDatabase, load_photos, save_photos
from stdloc.retrieval import (
    VOCABULARY_SAMPLE_PER_PHOTO,
    WHITENING_PHOTOS_PER_DIM,
    GlobalIndex,
    index_photos,
    train_whitening,
    vocabulary_sample,
)

WIDTH, HEIGHT, F = 320, 240, 300.0


def _ring(num_photos: int, radius: float = 4.0) -> list[Camera]:
    """Cameras on a 60-degree arc looking at the origin."""
    angles = np.linspace(-0.5, 0.5, num_photos)
    return [Camera.from_params(F, F, WIDTH / 2, HEIGHT / 2, WIDTH, HEIGHT,
                               look_at(np.array([radius * np.sin(a), -radius * np.cos(a), 1.0]),
                                       np.zeros(3))) for a in angles]


def _database(points: np.ndarray, desc: np.ndarray, cameras: list[Camera]) -> PhotoDatabase:
    """Every point seen by every camera, with its descriptor."""
    kps = []
    for cam in cameras:
        xc = cam.w2c[:3, :3] @ points.T + cam.w2c[:3, 3:]
        kps.append(((cam.K @ xc)[:2] / xc[2]).T.astype(np.float32))
    n = len(points)
    return PhotoDatabase([f"p{i}.png" for i in range(len(cameras))],
                         np.array([[WIDTH, HEIGHT]] * len(cameras)),
                         np.stack([c.K for c in cameras]), np.stack([c.w2c for c in cameras]),
                         np.arange(len(cameras) + 1) * n, np.concatenate(kps),
                         np.tile(desc, (len(cameras), 1)).astype(np.float16),
                         np.full((n * len(cameras), 3), np.nan, np.float32), {})


def _points(num: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    points = rng.uniform([-0.8, -0.8, -0.2], [0.8, 0.8, 0.2], size=(num, 3))
    desc = rng.normal(size=(num, 16)).astype(np.float32)
    return points, desc / np.linalg.norm(desc, axis=1, keepdims=True)


def test_a_track_with_two_keypoints_of_one_photo_is_split_strongest_first() -> None:
    # keypoints 0, 3 in photo 0; 1 in photo 1; 2 in photo 2; 4 in photo 3 and 5 in photo 1
    photo = np.array([0, 1, 2, 0, 3, 1])
    a, b = np.array([0, 1, 2, 4]), np.array([1, 2, 3, 5])
    sim = np.array([0.99, 0.98, 0.80, 0.9], dtype=np.float32)
    labels = np.array([0, 0, 0, 0, 1, 1])  # the chain 0-1-2-3 holds photo 0 twice
    out = _split_tracks(labels, photo, a, b, sim)
    assert out[0] == out[1] == out[2] != out[3]  # the weakest match (2-3) is the one skipped
    assert out[4] == out[5] == 1  # a consistent component keeps its label
    assert len(set(out[:4].tolist())) == 2
    dropped = _drop_conflicts(labels, photo)  # the default: no track from the chain at all
    assert len(set(dropped[:4].tolist())) == 4 and dropped[4] == dropped[5] == 1


def test_long_tracks_triangulate_without_padding_memory() -> None:
    """Every point seen in every photo: one track per point as long as the photo count. The
    peak memory per photo stays flat from 16 to 96 photos (padding to the longest track and a
    full SVD grew it with the square of the track length)."""
    points, desc = _points(400)
    config = PhotoStageConfig(track_photos=4, min_similarity=0.5)
    per_photo = []
    for num in (16, 96):
        db = _database(points, desc, _ring(num))
        tracemalloc.start()
        tracked, metrics = triangulate_tracks(db, config, extent=4.0)
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        assert metrics["longest_track"] == num and metrics["num_tracks"] == len(points)
        truth = np.tile(points, (num, 1))
        np.testing.assert_allclose(tracked, truth, atol=1e-4)
        per_photo.append(peak / num)
    assert per_photo[1] < 1.5 * per_photo[0], per_photo


def test_the_vocabulary_sample_keeps_only_its_rows_of_each_photo() -> None:
    """Building a retrieval index holds the sample's rows, not every photo's descriptors: a
    view of each photo's first rows kept the whole photo alive (1.6 GB at the 10,000-view
    building's 13,028 routed photos)."""
    keypoints, dim = 512, 16

    def photos(num: int):
        rng = np.random.default_rng(0)
        for _ in range(num):
            yield rng.standard_normal((keypoints, dim)).astype(np.float32)  # [K, D]

    for num in (50, 500):
        tracemalloc.start()
        sample = vocabulary_sample(photos(num), num)
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        assert sample.shape == (num * VOCABULARY_SAMPLE_PER_PHOTO, dim)
        one_photo = keypoints * dim * 4
        assert peak < 2 * sample.nbytes + 8 * one_photo, (num, peak, sample.nbytes)


def test_a_whitened_index_needs_enough_photos_and_survives_its_file() -> None:
    """Whitening applies from :data:`WHITENING_PHOTOS_PER_DIM` photos a dimension; a whitened
    index finds each photo from its own descriptors, and reads back from its bytes giving the
    same neighbours and similarities."""
    photos = [np.asarray(d, np.float32) for d in _random_photos(80, per_photo=48)
              .photo_descriptors()]

    def index(dims: int):
        return index_photos(lambda: iter(photos), len(photos), 16, 0, dims)

    assert isinstance(index(80 // WHITENING_PHOTOS_PER_DIM + 1).index, faiss.IndexFlatIP)
    whitened = index(80 // WHITENING_PHOTOS_PER_DIM)
    assert isinstance(whitened.index, faiss.IndexPreTransform) and whitened.index.d == 16 * 16
    again = GlobalIndex.from_bytes(whitened.vocabulary, whitened.to_bytes())
    for f in (0, 33, 79):
        found, sims = whitened.search(photos[f], 5)
        assert found[0] == f and sims[0] == pytest.approx(1.0, abs=1e-4)
        found2, sims2 = again.search(photos[f], 5)
        assert np.array_equal(found, found2) and np.array_equal(sims, sims2)
    with pytest.raises(ValueError, match="dimensions"):
        train_whitening(np.zeros((10, 32), np.float32), 11)


class _CountingDatabase(PhotoDatabase):
    """A database that counts the photos whose descriptors are read."""

    reads: list[int]

    def retrieval_descriptors(self, f: int) -> torch.Tensor:
        self.reads.append(f)
        return super().retrieval_descriptors(f)

    def photo(self, f: int):
        self.reads.append(f)
        return super().photo(f)


def _random_photos(num_photos: int, per_photo: int = 128, seed: int = 0) -> PhotoDatabase:
    """Photos of random unit descriptors (each photo its own) at the ring's cameras."""
    return PhotoDatabase.random(_ring(num_photos), per_photo, 16, seed).with_index(16)


def test_retrieval_reads_the_shortlist_whatever_the_photo_count() -> None:
    shortlist = 10
    for num in (30, 300):
        db = _random_photos(num)
        counting = _CountingDatabase(**{f.name: getattr(db, f.name)
                                        for f in dataclasses.fields(db)})
        object.__setattr__(counting, "reads", [])
        target = num // 3
        lo = int(db.offsets[target])
        desc = torch.from_numpy(db.descriptors[lo:lo + 100].astype(np.float32))
        query = SparseFeatures(np.zeros((100, 2)), desc, np.ones(100, np.float32))
        found = retrieve_photos(counting, query, 3, 0.75, shortlist)
        assert found[0] == target
        assert len(counting.reads) == shortlist, (num, len(counting.reads))


def test_photo_file_is_memory_mapped_with_its_index(tmp_path: Path) -> None:
    db = _random_photos(80)  # every array above the 64 kB mapped from the file
    path = save_photos(db, tmp_path / "photos.npz")
    back = load_photos(path, feature_dim=16)
    for key in ("keypoints", "descriptors", "points"):
        assert isinstance(getattr(back, key), np.memmap), key
        np.testing.assert_array_equal(getattr(back, key), getattr(db, key))
    query = np.asarray(db.descriptors[db.offsets[7]:db.offsets[8]], dtype=np.float32)
    ids, sims = back.index.search(query, 5)
    ids0, sims0 = db.index.search(query, 5)
    assert ids[0] == 7 and (ids == ids0).all() and np.allclose(sims, sims0)
    # a version-1 file (no index) is read and its index built
    with np.load(path) as z:
        old = {k: z[k] for k in z.files if k not in ("vocabulary", "retrieval_index")}
    old["version"] = np.array(1)
    np.savez(tmp_path / "v1.npz", **old)
    v1 = load_photos(tmp_path / "v1.npz")
    assert v1.index is not None and v1.index.search(query, 1)[0][0] == 7
    # a version-2 file without its index is an error naming the keys
    old["version"] = np.array(2)
    np.savez(tmp_path / "v2.npz", **old)
    with pytest.raises(ValueError, match=r"missing keys \['vocabulary', 'retrieval_index'\]"):
        load_photos(tmp_path / "v2.npz")


def test_a_corrupt_photo_file_blocks_only_the_photo_refinement(small_map: Path,
                                                               tmp_path: Path) -> None:
    from stdloc.localize import Localizer, LocalizerConfig
    from stdloc.photodb import PhotoFormatError

    copy = tmp_path / "map"
    shutil.copytree(small_map, copy)
    assert isinstance(Localizer.from_map(copy).photos.descriptors, np.memmap)
    (copy / "photos.npz").write_bytes(b"not a zip")
    with pytest.raises(PhotoFormatError, match="truncated or corrupt"):
        Localizer.from_map(copy)
    assert Localizer.from_map(copy, LocalizerConfig(photos=None)).photos is None


def test_the_sparse_ransac_budget_is_capped_only_before_the_photo_refinement(localizer) -> None:
    """With photos the sparse stage stops at PhotoConfig.sparse_max_iterations (its pose is
    refined by the photos); the paper's pipeline keeps its 100,000."""
    import dataclasses as dc

    from stdloc.localize import Localizer

    assert localizer.config.sparse.ransac.max_iterations == 100_000
    assert localizer.sparse_config.ransac.max_iterations == 10_000
    paper = Localizer(localizer.gaussians, localizer.landmarks, localizer.detector,
                      localizer.extractor, localizer.map_longest_edge,
                      dc.replace(localizer.config, photos=None), photos=localizer.photos)
    assert paper.sparse_config.ransac.max_iterations == 100_000
    rng = np.random.default_rng(0)
    noise = rng.integers(0, 256, (120, 160, 3), dtype=np.uint8)
    from stdloc.cameras import Camera as Cam

    cam = Cam.from_params(114.25, 114.25, 80.0, 60.0, 160, 120)
    result = localizer.localize(noise, cam)
    assert not result.success
    assert result.sparse.pose.iterations <= 10_000
