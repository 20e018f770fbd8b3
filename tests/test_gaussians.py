"""Tests of FeatureGaussians: point-cloud initialisation, SH colour helpers and PLY I/O."""

from __future__ import annotations

import math
import os
import tempfile
from pathlib import Path

import numpy as np
import plyfile
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from stdloc.data.frames import PointCloud
from stdloc.gaussians import (
    SH_C0,
    FeatureGaussians,
    PlyFormatError,
    load_ply,
    ply_property_names,
    rgb_to_sh,
    save_ply,
    sh_to_rgb,
)
from stdloc.ply import read_ply_means

# -- helpers ----------------------------------------------------------------------------------


def random_gaussians(n: int, sh_degree: int, feature_dim: int, seed: int = 0) -> FeatureGaussians:
    """Random float32 Gaussians with every field filled (no structure assumed)."""
    gen = torch.Generator().manual_seed(seed)
    k = (sh_degree + 1) ** 2

    def r(*shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=gen)

    return FeatureGaussians(means=r(n, 3), quats=r(n, 4), log_scales=r(n, 3),
                            opacity_logits=r(n), sh=r(n, k, 3), features=r(n, feature_dim))


def assert_bitwise_equal(a: FeatureGaussians, b: FeatureGaussians) -> None:
    for name in FeatureGaussians.field_names():
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype == torch.float32, name
        assert x.shape == y.shape, name
        assert torch.equal(x.view(torch.int32), y.view(torch.int32)), name


def write_raw_ply(path: Path, columns: dict[str, np.ndarray], text: bool = False,
                  types: dict[str, str] | None = None) -> Path:
    """A PLY with one ``vertex`` property per column, in the given order: float32 unless
    ``types`` names another numpy type for it."""
    n = len(next(iter(columns.values()))) if columns else 0
    records = np.empty(n, dtype=[(name, (types or {}).get(name, "<f4")) for name in columns])
    for name, values in columns.items():
        records[name] = values
    plyfile.PlyData([plyfile.PlyElement.describe(records, "vertex")], text=text).write(str(path))
    return path


def columns_3dgs(n: int = 5, n_rest: int = 45, feature_dim: int = 0,
                 normals: bool = True) -> dict[str, np.ndarray]:
    """Columns of a 3DGS-style vertex element (random values)."""
    rng = np.random.default_rng(1)
    names = ["x", "y", "z"] + (["nx", "ny", "nz"] if normals else [])
    names += [f"f_dc_{i}" for i in range(3)] + [f"f_rest_{i}" for i in range(n_rest)]
    names += ["opacity"] + [f"scale_{i}" for i in range(3)] + [f"rot_{i}" for i in range(4)]
    names += [f"feat_{i}" for i in range(feature_dim)]
    return {name: rng.standard_normal(n).astype(np.float32) for name in names}


def temp_files(directory: Path) -> list[str]:
    return [p.name for p in directory.iterdir() if p.name.endswith(".tmp")]


# -- SH colour helpers -----------------------------------------------------------------------


def test_the_sh_basis_is_orthonormal_on_the_sphere() -> None:
    """The 16 real SH basis functions the renderer evaluates (``SH_C0`` and the higher
    degrees' constants) integrate to the identity over the sphere: a wrong constant or sign
    convention would not."""
    from stdloc.render.sh import _basis

    # Gauss-Legendre in cos(theta) x uniform in phi: exact for these polynomials
    x, w = np.polynomial.legendre.leggauss(12)
    phi = np.linspace(0.0, 2 * np.pi, 24, endpoint=False)
    ct, ph = np.meshgrid(x, phi, indexing="ij")
    st = np.sqrt(1 - ct**2)
    dirs = torch.from_numpy(np.stack([st * np.cos(ph), st * np.sin(ph), ct], -1).reshape(-1, 3))
    weights = torch.from_numpy((w[:, None] * np.full(len(phi), 2 * np.pi / len(phi)))
                               .reshape(-1))
    Y = torch.stack(_basis(dirs, 3), -1)  # [P, 16]
    gram = Y.T @ (Y * weights[:, None])
    torch.testing.assert_close(gram, torch.eye(16, dtype=gram.dtype), atol=1e-12, rtol=0)
    assert Y[0, 0].item() == SH_C0


def test_rgb_sh_round_trip_tensor_and_array() -> None:
    rgb = torch.rand(100, 3, dtype=torch.float64)
    torch.testing.assert_close(sh_to_rgb(rgb_to_sh(rgb)), rgb, rtol=0, atol=1e-15)
    arr = np.random.default_rng(0).random((7, 3))
    np.testing.assert_allclose(sh_to_rgb(rgb_to_sh(arr)), arr, rtol=0, atol=1e-15)
    assert rgb_to_sh(0.5) == 0.0
    assert sh_to_rgb(0.0) == 0.5
    assert rgb_to_sh(1.0) == pytest.approx(0.5 / SH_C0)


# -- from_point_cloud -------------------------------------------------------------------------


def brute_force_log_scales(xyz: np.ndarray, k: int = 3) -> np.ndarray:
    d2 = ((xyz[:, None, :] - xyz[None, :, :]) ** 2).sum(-1)  # [N, N]
    np.fill_diagonal(d2, np.inf)
    nearest = np.sort(d2, axis=1)[:, :k]  # [N, k]
    return np.log(np.sqrt(np.maximum(nearest.mean(axis=1), 1e-7)))


@pytest.fixture
def cloud() -> PointCloud:
    rng = np.random.default_rng(3)
    return PointCloud(rng.standard_normal((40, 3)) * [1.0, 2.0, 0.5], rng.random((40, 3)))


def test_from_point_cloud_fields(cloud: PointCloud) -> None:
    g = FeatureGaussians.from_point_cloud(cloud, feature_dim=16, sh_degree=3, init_opacity=0.1)
    n = len(cloud)
    assert (len(g), g.sh_degree, g.feature_dim) == (n, 3, 16)
    assert all(t.dtype == torch.float32 for t in g.tensors().values())
    torch.testing.assert_close(g.means, torch.from_numpy(cloud.xyz).float())
    torch.testing.assert_close(g.sh[:, 0], torch.from_numpy(rgb_to_sh(cloud.rgb)).float())
    torch.testing.assert_close(sh_to_rgb(g.sh[:, 0]).double(), torch.from_numpy(cloud.rgb),
                               rtol=0, atol=1e-6)
    assert torch.count_nonzero(g.sh[:, 1:]) == 0
    assert torch.equal(g.quats, torch.tensor([[1.0, 0.0, 0.0, 0.0]]).expand(n, 4))
    torch.testing.assert_close(g.opacities, torch.full((n,), 0.1))
    assert torch.equal(g.log_scales[:, 0], g.log_scales[:, 1])
    assert torch.equal(g.log_scales[:, 0], g.log_scales[:, 2])


def test_from_point_cloud_scales_match_brute_force(cloud: PointCloud) -> None:
    g = FeatureGaussians.from_point_cloud(cloud, feature_dim=0, dtype=torch.float64)
    expected = torch.from_numpy(brute_force_log_scales(cloud.xyz))
    torch.testing.assert_close(g.log_scales[:, 0], expected, rtol=0, atol=1e-12)


def test_from_point_cloud_duplicate_points_are_clamped() -> None:
    xyz = np.array([[0.0, 0, 0]] * 4 + [[1.0, 0, 0], [5.0, 5, 5]])
    g = FeatureGaussians.from_point_cloud(PointCloud(xyz, np.zeros_like(xyz)), 4,
                                          dtype=torch.float64)
    assert torch.isfinite(g.log_scales).all()
    clamped = torch.full((4,), 0.5 * math.log(1e-7), dtype=torch.float64)
    torch.testing.assert_close(g.log_scales[:4, 0], clamped)
    torch.testing.assert_close(g.log_scales[:, 0], torch.from_numpy(brute_force_log_scales(xyz)))


@pytest.mark.parametrize("n", [2, 3])
def test_from_point_cloud_tiny_clouds_use_all_other_points(n: int) -> None:
    xyz = np.arange(3 * n, dtype=np.float64).reshape(n, 3) ** 2
    g = FeatureGaussians.from_point_cloud(PointCloud(xyz, np.zeros_like(xyz)), 2,
                                          dtype=torch.float64)
    expected = brute_force_log_scales(xyz, k=n - 1)
    torch.testing.assert_close(g.log_scales[:, 0], torch.from_numpy(expected))


def test_from_point_cloud_empty_and_single() -> None:
    empty = FeatureGaussians.from_point_cloud(PointCloud(np.zeros((0, 3)), np.zeros((0, 3))), 8)
    assert len(empty) == 0 and empty.feature_dim == 8 and empty.sh.shape == (0, 16, 3)
    with pytest.raises(ValueError, match="at least 2 points"):
        FeatureGaussians.from_point_cloud(PointCloud(np.zeros((1, 3)), np.zeros((1, 3))), 8)


def test_from_point_cloud_features_are_seeded(cloud: PointCloud) -> None:
    a = FeatureGaussians.from_point_cloud(cloud, feature_dim=32, seed=7)
    b = FeatureGaussians.from_point_cloud(cloud, feature_dim=32, seed=7)
    c = FeatureGaussians.from_point_cloud(cloud, feature_dim=32, seed=8)
    torch.manual_seed(123)  # the global RNG must not matter
    d = FeatureGaussians.from_point_cloud(cloud, feature_dim=32, seed=7)
    assert torch.equal(a.features, b.features) and torch.equal(a.features, d.features)
    assert not torch.equal(a.features, c.features)
    assert (a.features.norm(dim=1) > 0).all()
    assert a.features.abs().max() < 1.0  # small values


@pytest.mark.parametrize("sh_degree", [0, 1, 2, 3])
def test_from_point_cloud_sh_degree_and_dtype(cloud: PointCloud, sh_degree: int) -> None:
    g = FeatureGaussians.from_point_cloud(cloud, 3, sh_degree=sh_degree, dtype=torch.float64)
    assert g.sh.shape == (len(cloud), (sh_degree + 1) ** 2, 3)
    assert all(t.dtype == torch.float64 for t in g.tensors().values())


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"feature_dim": -1}, "feature_dim"),
    ({"feature_dim": 4, "sh_degree": 4}, "SH degree"),
    ({"feature_dim": 4, "init_opacity": 0.0}, "opacity"),
    ({"feature_dim": 4, "init_opacity": 1.0}, "opacity"),
])
def test_from_point_cloud_bad_arguments(cloud: PointCloud, kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        FeatureGaussians.from_point_cloud(cloud, **kwargs)


# -- PLY layout and round trip ----------------------------------------------------------------


def reference_3dgs_names(n_rest: int) -> list[str]:
    """3DGS ``GaussianModel.construct_list_of_attributes`` for ``n_rest`` f_rest properties."""
    names = ["x", "y", "z", "nx", "ny", "nz"]
    names += [f"f_dc_{i}" for i in range(3)]
    names += [f"f_rest_{i}" for i in range(n_rest)]
    names.append("opacity")
    names += [f"scale_{i}" for i in range(3)]
    names += [f"rot_{i}" for i in range(4)]
    return names


@pytest.mark.parametrize("sh_degree", [0, 1, 2, 3])
@pytest.mark.parametrize("feature_dim", [0, 3])
def test_header_matches_3dgs_layout(tmp_path: Path, sh_degree: int, feature_dim: int) -> None:
    path = save_ply(random_gaussians(4, sh_degree, feature_dim), tmp_path / "map.ply")
    ply = plyfile.PlyData.read(str(path))
    assert not ply.text and ply.byte_order == "<"
    assert [el.name for el in ply.elements] == ["vertex"]
    vertex = ply["vertex"]
    assert vertex.count == 4
    n_rest = 3 * ((sh_degree + 1) ** 2 - 1)
    expected = reference_3dgs_names(n_rest) + [f"feat_{i}" for i in range(feature_dim)]
    assert [p.name for p in vertex.properties] == expected
    assert ply_property_names(sh_degree, feature_dim) == expected
    assert {p.val_dtype for p in vertex.properties} == {"f4"}
    assert "format binary_little_endian 1.0" in str(ply.header)


def test_ply_values_are_stored_as_3dgs_does(tmp_path: Path) -> None:
    g = random_gaussians(6, 3, 2)
    vertex = plyfile.PlyData.read(str(save_ply(g, tmp_path / "m.ply")))["vertex"].data
    rest = g.sh[:, 1:].transpose(1, 2).reshape(6, 45)  # 3DGS: channel-major f_rest
    for c in range(3):
        for j in range(15):  # f_rest_{c * (K-1) + j} is coefficient j + 1 of channel c
            assert np.array_equal(vertex[f"f_rest_{c * 15 + j}"], g.sh[:, 1 + j, c].numpy())
    assert np.array_equal(np.stack([vertex[f"f_rest_{i}"] for i in range(45)], 1), rest.numpy())
    assert np.array_equal(np.stack([vertex[f"f_dc_{i}"] for i in range(3)], 1), g.sh[:, 0].numpy())
    assert np.array_equal(vertex["opacity"], g.opacity_logits.numpy())
    assert np.array_equal(np.stack([vertex[f"scale_{i}"] for i in range(3)], 1),
                          g.log_scales.numpy())
    assert np.array_equal(np.stack([vertex[f"rot_{i}"] for i in range(4)], 1), g.quats.numpy())
    for name in ("nx", "ny", "nz"):
        assert not vertex[name].any()


@pytest.mark.parametrize("sh_degree", [0, 1, 2, 3])
@pytest.mark.parametrize("feature_dim", [0, 1, 7])
@pytest.mark.parametrize("n", [0, 1, 13])
def test_round_trip_is_bitwise(tmp_path: Path, n: int, sh_degree: int, feature_dim: int) -> None:
    g = random_gaussians(n, sh_degree, feature_dim, seed=n + sh_degree)
    h = load_ply(save_ply(g, tmp_path / "m.ply"))
    assert_bitwise_equal(g, h)


def test_round_trip_special_values(tmp_path: Path) -> None:
    g = random_gaussians(8, 2, 5)
    specials = torch.tensor([0.0, -0.0, float("inf"), -float("inf"), float("nan"), 1e-45,
                             -3.4028235e38, 1.1754944e-38])
    g.features[:, 0] = specials
    g.sh[:, 3, 1] = specials
    g.means[:, 2] = specials
    assert_bitwise_equal(g, load_ply(save_ply(g, tmp_path / "m.ply")))


@settings(max_examples=30, deadline=None)
@given(
    sh_degree=st.integers(0, 3),
    feature_dim=st.integers(0, 20),
    n=st.integers(0, 6),
    data=st.data(),
)
def test_round_trip_hypothesis(sh_degree: int, feature_dim: int, n: int, data) -> None:
    k = (sh_degree + 1) ** 2
    floats = hnp.from_dtype(np.dtype(np.float32), allow_nan=True, allow_infinity=True)

    def arr(*shape: int) -> torch.Tensor:
        return torch.from_numpy(data.draw(hnp.arrays(np.float32, shape, elements=floats)))

    g = FeatureGaussians(means=arr(n, 3), quats=arr(n, 4), log_scales=arr(n, 3),
                         opacity_logits=arr(n), sh=arr(n, k, 3), features=arr(n, feature_dim))
    with tempfile.TemporaryDirectory() as d:
        assert_bitwise_equal(g, load_ply(save_ply(g, Path(d) / "m.ply")))


def test_save_accepts_other_dtypes_and_grad_tensors(tmp_path: Path) -> None:
    g = random_gaussians(5, 1, 3).to("cpu", torch.float64).requires_grad_(True)
    h = load_ply(save_ply(g, tmp_path / "m.ply"), dtype=torch.float64)
    for name in FeatureGaussians.field_names():
        assert getattr(h, name).dtype == torch.float64
        assert torch.equal(getattr(h, name), getattr(g, name).detach().float().double())


def test_method_wrappers(tmp_path: Path) -> None:
    g = random_gaussians(3, 2, 4)
    path = g.save_ply(tmp_path / "sub" / "dir" / "m.ply")  # parents created
    assert path == tmp_path / "sub" / "dir" / "m.ply"
    assert_bitwise_equal(g, FeatureGaussians.load_ply(str(path)))


def test_load_plain_3dgs_ply(tmp_path: Path) -> None:
    cols = columns_3dgs(n=5, n_rest=45)
    g = load_ply(write_raw_ply(tmp_path / "point_cloud.ply", cols))
    assert (len(g), g.sh_degree, g.feature_dim) == (5, 3, 0)
    assert g.features.shape == (5, 0)
    assert np.array_equal(g.means[:, 1].numpy(), cols["y"])
    assert np.array_equal(g.sh[:, 0, 2].numpy(), cols["f_dc_2"])
    assert np.array_equal(g.sh[:, 1 + 4, 2].numpy(), cols[f"f_rest_{2 * 15 + 4}"])
    assert np.array_equal(g.opacity_logits.numpy(), cols["opacity"])
    assert np.array_equal(g.log_scales[:, 2].numpy(), cols["scale_2"])
    assert np.array_equal(g.quats[:, 3].numpy(), cols["rot_3"])


def test_load_without_normals_shuffled_order_and_ascii(tmp_path: Path) -> None:
    g = random_gaussians(4, 1, 2)
    vertex = plyfile.PlyData.read(str(save_ply(g, tmp_path / "m.ply")))["vertex"].data
    names = [n for n in vertex.dtype.names if n not in ("nx", "ny", "nz")]
    shuffled = {name: vertex[name] for name in reversed(names)}
    assert_bitwise_equal(g, load_ply(write_raw_ply(tmp_path / "r.ply", shuffled)))
    ascii_g = load_ply(write_raw_ply(tmp_path / "a.ply", shuffled, text=True))
    for name in FeatureGaussians.field_names():
        torch.testing.assert_close(getattr(ascii_g, name), getattr(g, name))


def test_a_ply_with_other_property_types_reads_like_float32(tmp_path: Path) -> None:
    """The one-matrix read of an all-float32 vertex and the per-column read of a mixed one
    (a double and an int property beside the float32 ones) give the same Gaussians."""
    g = random_gaussians(6, 1, 3)
    vertex = plyfile.PlyData.read(str(save_ply(g, tmp_path / "m.ply")))["vertex"].data
    mixed = {name: vertex[name] for name in vertex.dtype.names}
    mixed["flags"] = np.arange(6)
    path = write_raw_ply(tmp_path / "mixed.ply", mixed, types={"x": "<f8", "flags": "<i4"})
    assert plyfile.PlyData.read(str(path))["vertex"].data.dtype["x"] == np.float64
    assert_bitwise_equal(g, load_ply(path))


@pytest.mark.parametrize("step", [1, 4])
def test_the_means_alone_read_like_the_whole_ply(tmp_path: Path, step: int) -> None:
    """:func:`read_ply_means` (a chunked map's scene radius) gives the means
    :func:`load_ply` gives, of an all-float32 vertex and of a mixed one."""
    g = random_gaussians(9, 1, 3)
    path = save_ply(g, tmp_path / "m.ply")
    vertex = plyfile.PlyData.read(str(path))["vertex"].data
    mixed = write_raw_ply(tmp_path / "mixed.ply", {n: vertex[n] for n in vertex.dtype.names},
                          types={"y": "<f8"})
    for p in (path, mixed):
        means = read_ply_means(p, step)
        assert means.flags.c_contiguous and means.dtype == np.float32
        assert np.array_equal(means, load_ply(p).means.numpy()[::step])


def test_load_dtype_and_device(tmp_path: Path, device: torch.device) -> None:
    g0 = random_gaussians(2, 0, 1)
    g = load_ply(save_ply(g0, tmp_path / "m.ply"), dtype=torch.float64, device=device)
    assert all(t.dtype == torch.float64 and t.device.type == device.type
               for t in g.tensors().values())
    # and from that device back to a file: the same float32 values
    again = load_ply(save_ply(g, tmp_path / "again.ply"))
    for name in FeatureGaussians.field_names():
        torch.testing.assert_close(getattr(again, name), getattr(g0, name), atol=0, rtol=0)


# -- atomic writes ----------------------------------------------------------------------------


def test_save_leaves_no_temp_file_and_overwrites(tmp_path: Path) -> None:
    path = tmp_path / "m.ply"
    save_ply(random_gaussians(3, 0, 0), path)
    b = random_gaussians(9, 3, 4, seed=5)
    save_ply(b, path)
    assert sorted(os.listdir(tmp_path)) == ["m.ply"]
    assert_bitwise_equal(b, load_ply(path))


def test_failed_write_keeps_existing_file(tmp_path: Path, monkeypatch) -> None:
    path = tmp_path / "m.ply"
    save_ply(random_gaussians(3, 1, 2), path)
    before = path.read_bytes()

    def broken_write(self, stream) -> None:
        stream.write(b"ply\nformat binary_little_endian 1.0\n")  # half a file, then fail
        raise OSError("disk full")

    monkeypatch.setattr(plyfile.PlyData, "write", broken_write)
    with pytest.raises(OSError, match="disk full"):
        save_ply(random_gaussians(50, 3, 8), path)
    assert path.read_bytes() == before
    assert temp_files(tmp_path) == []
    assert sorted(os.listdir(tmp_path)) == ["m.ply"]


def test_failed_replace_leaves_no_temp_file(tmp_path: Path, monkeypatch) -> None:
    def broken_replace(src, dst) -> None:
        raise PermissionError("replace refused")

    monkeypatch.setattr(os, "replace", broken_replace)
    with pytest.raises(PermissionError):
        save_ply(random_gaussians(2, 0, 0), tmp_path / "m.ply")
    assert os.listdir(tmp_path) == []


# -- malformed files --------------------------------------------------------------------------


def test_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "nope.ply"
    with pytest.raises(FileNotFoundError, match="nope.ply") as info:
        load_ply(path)
    assert info.value.filename == str(path)


def test_directory_is_not_a_ply(tmp_path: Path) -> None:
    with pytest.raises(PlyFormatError, match="not a regular file"):
        load_ply(tmp_path)


@pytest.mark.parametrize("content", [b"", b"hello world\n", b"\xff\xfe\x00\x01binary junk",
                                     b"OFF\n3 1 0\n"])
def test_not_a_ply(tmp_path: Path, content: bytes) -> None:
    path = tmp_path / "junk.ply"
    path.write_bytes(content)
    with pytest.raises(PlyFormatError) as info:
        load_ply(path)
    message = str(info.value)
    assert "junk.ply" in message
    assert "not a PLY" in message or "unreadable PLY" in message
    assert isinstance(info.value, ValueError)


def test_truncated_files(tmp_path: Path) -> None:
    path = save_ply(random_gaussians(10, 1, 3), tmp_path / "full.ply")
    raw = path.read_bytes()
    header_len = raw.index(b"end_header\n") + len(b"end_header\n")
    row = 4 * len(ply_property_names(1, 3))
    assert len(raw) == header_len + 10 * row
    header_cuts = [0, 2, 20, header_len // 2, header_len - 3]
    data_cuts = [header_len + 1, header_len + row, header_len + 4 * row + row // 2,
                 len(raw) - 1]
    for cut in header_cuts + data_cuts:
        bad = tmp_path / f"cut_{cut}.ply"
        bad.write_bytes(raw[:cut])
        with pytest.raises(PlyFormatError) as info:
            load_ply(bad)
        message = str(info.value)
        assert f"cut_{cut}.ply" in message, message
        if cut in data_cuts:
            assert "truncated" in message and "early end-of-file" in message, message
        else:
            assert "header" in message, message
    # the header alone with no rows is also truncated (10 vertices announced)
    (tmp_path / "header_only.ply").write_bytes(raw[:header_len])
    with pytest.raises(PlyFormatError, match=r"header_only\.ply.*truncated"):
        load_ply(tmp_path / "header_only.ply")


@pytest.mark.parametrize("drop", ["x", "opacity", "rot_2", "scale_0", "f_dc_1"])
def test_missing_required_property(tmp_path: Path, drop: str) -> None:
    cols = columns_3dgs(n_rest=9)
    del cols[drop]
    path = write_raw_ply(tmp_path / f"no_{drop}.ply", cols)
    with pytest.raises(PlyFormatError, match=rf"no_{drop}\.ply.*lacks required.*'{drop}'"):
        load_ply(path)


def test_non_contiguous_f_rest(tmp_path: Path) -> None:
    cols = columns_3dgs(n_rest=10)
    del cols["f_rest_3"]  # 9 properties, but numbered 0..2, 4..9
    path = write_raw_ply(tmp_path / "gap_rest.ply", cols)
    with pytest.raises(PlyFormatError, match=r"gap_rest\.ply.*f_rest_\* .*contiguous") as info:
        load_ply(path)
    assert "'f_rest_3'" in str(info.value) and "'f_rest_9'" in str(info.value)


def test_non_contiguous_feat(tmp_path: Path) -> None:
    cols = columns_3dgs(n_rest=0, feature_dim=3)
    cols["feat_7"] = cols.pop("feat_1")
    path = write_raw_ply(tmp_path / "gap_feat.ply", cols)
    with pytest.raises(PlyFormatError, match=r"gap_feat\.ply.*feat_\* .*contiguous") as info:
        load_ply(path)
    assert "'feat_1'" in str(info.value) and "'feat_7'" in str(info.value)


@pytest.mark.parametrize("n_rest", [3, 4, 6, 12, 44, 48])
def test_bad_f_rest_count(tmp_path: Path, n_rest: int) -> None:
    path = write_raw_ply(tmp_path / f"rest{n_rest}.ply", columns_3dgs(n_rest=n_rest))
    with pytest.raises(PlyFormatError, match=rf"rest{n_rest}\.ply: {n_rest} f_rest_\*"):
        load_ply(path)


def test_no_vertex_element(tmp_path: Path) -> None:
    records = np.zeros(3, dtype=[("x", "<f4")])
    path = tmp_path / "faces.ply"
    plyfile.PlyData([plyfile.PlyElement.describe(records, "face")]).write(str(path))
    with pytest.raises(PlyFormatError, match=r"faces\.ply: no 'vertex' element"):
        load_ply(path)


def test_list_property_rejected(tmp_path: Path) -> None:
    records = np.empty(2, dtype=[("x", "<f4"), ("idx", "O")])
    records["x"] = 1.0
    records["idx"] = [np.array([1, 2], np.int32), np.array([3], np.int32)]
    path = tmp_path / "lists.ply"
    plyfile.PlyData([plyfile.PlyElement.describe(records, "vertex")]).write(str(path))
    with pytest.raises(PlyFormatError, match=r"lists\.ply: vertex list properties.*'idx'"):
        load_ply(path)
