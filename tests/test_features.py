"""Tests of stdloc.features: protocol, registry, ALIKE and the weights resolver.

No test touches the network: an autouse fixture only lets ``file://`` URLs through urlopen,
and the user cache is redirected to a temporary directory.
"""

from __future__ import annotations

import hashlib
import os
import urllib.parse
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import torch

from stdloc.features import (
    ALIKE,
    ALIKE_VARIANTS,
    EXTRACTORS,
    KNOWN_WEIGHTS,
    ALIKEConfig,
    DenseExtractor,
    DenseFeatures,
    WeightsChecksumError,
    WeightsInfo,
    WeightsNotFoundError,
    available_extractors,
    create_extractor,
    default_cache_dir,
    resolve_weights,
)
from stdloc.features import weights as weights_mod
from stdloc.hashing import file_sha256

ALIKE_NAMES = ("alike-t", "alike-s", "alike-n", "alike-l")
REFERENCE_FILE = "alike_reference_outputs.npz"


# --------------------------------------------------------------------------- fixtures


@pytest.fixture(autouse=True)
def _isolated_env(
    monkeypatch: pytest.MonkeyPatch, tmp_path_factory: pytest.TempPathFactory
) -> None:
    """No real network, no real user cache, no inherited offline/weights settings."""
    real_urlopen = urllib.request.urlopen

    def file_only_urlopen(url: str, *args: object, **kwargs: object) -> object:
        if urllib.parse.urlparse(str(url)).scheme != "file":
            raise AssertionError(f"test tried to reach the network: {url}")
        return real_urlopen(url, *args, **kwargs)

    monkeypatch.setattr(urllib.request, "urlopen", file_only_urlopen)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path_factory.mktemp("xdg_cache")))
    monkeypatch.delenv("STDLOC_OFFLINE", raising=False)


@pytest.fixture(scope="session")
def shared_weights_dir() -> Path:
    """The directory with the published weights: $STDLOC_WEIGHTS_DIR or ../shared/weights."""
    env = os.environ.get("STDLOC_WEIGHTS_DIR", "").strip()
    source = "$STDLOC_WEIGHTS_DIR" if env else "the default ../shared/weights"
    cand = Path(env) if env else Path(__file__).resolve().parents[2] / "shared" / "weights"
    needed = [*(f"{n}.pth" for n in ALIKE_NAMES), REFERENCE_FILE]
    missing = [f for f in needed if not (cand / f).is_file()]
    if missing:
        pytest.fail(
            f"ALIKE test data missing from {cand} ({source}): {', '.join(missing)}; set "
            f"STDLOC_WEIGHTS_DIR to a directory holding alike-*.pth and {REFERENCE_FILE}"
        )
    return cand.resolve()


@pytest.fixture
def weights_env(shared_weights_dir: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """Point STDLOC_WEIGHTS_DIR at the shared weights for this test."""
    monkeypatch.setenv("STDLOC_WEIGHTS_DIR", str(shared_weights_dir))
    return shared_weights_dir


@pytest.fixture
def no_weights_env(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("STDLOC_WEIGHTS_DIR", raising=False)


def _write(path: Path, data: bytes) -> str:
    """Write ``data`` to ``path`` and return its SHA-256."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    return hashlib.sha256(data).hexdigest()


# --------------------------------------------------------------------------- ALIKE vs reference


@pytest.mark.parametrize("name", ["alike-t", "alike-n"])
def test_alike_reproduces_reference(name: str, weights_env: Path) -> None:
    ref = np.load(weights_env / REFERENCE_FILE)
    model = create_extractor(name, allow_download=False)
    image = torch.from_numpy(ref["image"])[None]  # [1, 3, 120, 160]
    with torch.inference_mode():
        feats = model(image)
    assert feats.stride == 1
    assert feats.descriptors.shape == (1, model.descriptor_dim, 120, 160)
    assert feats.scores is not None and feats.scores.shape == (1, 1, 120, 160)
    xy = torch.from_numpy(ref["points_xy"]).long()  # [64, 2] as (x, y)
    desc = feats.descriptors[0][:, xy[:, 1], xy[:, 0]].T.numpy()  # [64, D]
    np.testing.assert_allclose(desc, ref[f"{name}_desc_at_points"], rtol=0, atol=1e-5)
    np.testing.assert_allclose(feats.scores[0, 0].numpy(), ref[f"{name}_scores"], rtol=0, atol=1e-5)


@pytest.mark.parametrize("name", ALIKE_NAMES)
def test_alike_state_dict_loads_strictly(name: str, shared_weights_dir: Path) -> None:
    model = ALIKE.build(name)
    state = torch.load(shared_weights_dir / f"{name}.pth", map_location="cpu", weights_only=True)
    assert set(model.state_dict()) == set(state)
    model.load_state_dict(state, strict=True)
    loaded = ALIKE.from_pretrained(name, shared_weights_dir / f"{name}.pth")
    assert not loaded.training
    assert loaded.name == name
    assert (
        loaded.descriptor_dim == ALIKE_VARIANTS[name].dim == state["convhead2.weight"].shape[0] - 1
    )
    torch.testing.assert_close(loaded.convhead2.weight, state["convhead2.weight"])


def test_from_pretrained_via_env(weights_env: Path) -> None:
    model = ALIKE.from_pretrained("alike-t", allow_download=False)
    state = torch.load(weights_env / "alike-t.pth", map_location="cpu", weights_only=True)
    torch.testing.assert_close(model.block1.conv1.weight, state["block1.conv1.weight"])


# --------------------------------------------------------------------------- shapes & protocol


@pytest.mark.parametrize("name", ALIKE_NAMES)
@pytest.mark.parametrize("hw", [(37, 50), (1, 1), (64, 33)])
def test_alike_shapes_non_multiple_of_32(name: str, hw: tuple[int, int]) -> None:
    torch.manual_seed(0)
    model = create_extractor(name, pretrained=False)
    image = torch.rand(2, 3, *hw)
    with torch.inference_mode():
        feats = model(image)
    assert isinstance(feats, DenseFeatures)
    assert feats.stride == model.stride == 1
    assert feats.descriptors.shape == (2, model.descriptor_dim, *hw)
    assert feats.descriptor_dim == model.descriptor_dim == ALIKE_VARIANTS[name].dim
    assert feats.map_size == hw
    assert feats.scores is not None and feats.scores.shape == (2, 1, *hw)
    assert bool(((feats.scores >= 0) & (feats.scores <= 1)).all())
    norms = feats.descriptors.norm(dim=1)
    torch.testing.assert_close(norms, torch.ones_like(norms), atol=1e-5, rtol=0)


def test_alike_batch_is_independent_and_padding_is_zero(weights_env: Path) -> None:
    model = create_extractor("alike-t", allow_download=False)
    image = torch.rand(2, 3, 40, 70, generator=torch.Generator().manual_seed(1))
    padded = torch.zeros(2, 3, 64, 96)
    padded[..., :40, :70] = image
    with torch.inference_mode():
        both = model(image)
        first = model(image[:1])
        full = model(padded)
    torch.testing.assert_close(both.descriptors[:1], first.descriptors, atol=1e-6, rtol=0)
    # Bottom/right zero padding: the crop of a pre-padded input gives the same maps.
    torch.testing.assert_close(full.descriptors[..., :40, :70], both.descriptors, atol=1e-6, rtol=0)
    assert full.scores is not None and both.scores is not None
    torch.testing.assert_close(full.scores[..., :40, :70], both.scores, atol=1e-6, rtol=0)


def test_alike_gradcheck() -> None:
    torch.manual_seed(0)
    model = ALIKE(ALIKEConfig("alike-tiny", 2, 2, 3, 3, 4)).double()
    image = (0.1 + 0.8 * torch.rand(1, 3, 5, 6, dtype=torch.float64)).requires_grad_()

    def fn(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = model(x)
        assert out.scores is not None
        return out.descriptors, out.scores

    assert torch.autograd.gradcheck(fn, (image,), eps=1e-6, atol=1e-5, fast_mode=True)


def test_construction_does_no_io(no_weights_env: None, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("STDLOC_OFFLINE", "1")

    def fail(*args: object, **kwargs: object) -> None:
        raise AssertionError("construction must not resolve weights")

    monkeypatch.setattr(weights_mod, "resolve_weights", fail)
    for name in ALIKE_NAMES:
        model = create_extractor(name, pretrained=False)
        assert isinstance(model, DenseExtractor) and not model.training
        assert ALIKE(ALIKE_VARIANTS[name]).name == name


def test_registry_names_and_unknown_name() -> None:
    assert available_extractors() == (*ALIKE_NAMES, "superpoint", "xfeat")
    assert tuple(EXTRACTORS) == available_extractors()
    with pytest.raises(TypeError):
        EXTRACTORS["x"] = EXTRACTORS["alike-t"]  # type: ignore[index]
    with pytest.raises(ValueError, match="unknown extractor 'alike-xl'") as info:
        create_extractor("alike-xl", pretrained=False)
    for name in ALIKE_NAMES:
        assert name in str(info.value)
    with pytest.raises(ValueError, match="alike-n"):
        ALIKE.build("nope")


@pytest.mark.parametrize(
    ("image", "match"),
    [
        (np.zeros((1, 3, 8, 8), np.float32), "torch.Tensor"),
        (torch.rand(3, 8, 8), r"4-D .*\(3, 8, 8\).*image\[None\]"),
        (torch.rand(1, 1, 8, 8), r"3 \(RGB\) channels.*\(1, 1, 8, 8\)"),
        (torch.randint(0, 255, (1, 3, 8, 8), dtype=torch.uint8), r"floating-point.*uint8.*255"),
        (torch.rand(1, 3, 8, 8) * 255, r"\[0, 1\].*max .*divide 0-255"),
        (torch.rand(1, 3, 8, 8) - 0.5, r"\[0, 1\].*min -"),
        (torch.full((1, 3, 8, 8), float("nan")), "NaN"),
        (torch.rand(1, 3, 0, 8), "non-empty"),
    ],
)
def test_invalid_inputs_raise(image: object, match: str) -> None:
    model = create_extractor("alike-t", pretrained=False)
    with pytest.raises(ValueError, match=match):
        model(image)  # type: ignore[arg-type]


def test_float64_input_is_cast_and_tolerance_allows_overshoot() -> None:
    """Resampling overshoot up to IMAGE_RANGE_TOLERANCE (0.05) outside [0, 1] is accepted and
    gives the float32 model's output for the same pixels; beyond it the image is refused."""
    from stdloc.features.base import IMAGE_RANGE_TOLERANCE

    model = create_extractor("alike-t", pretrained=False)
    image = torch.rand(1, 3, 9, 9, dtype=torch.float64) * 1.02 - 0.01
    image[0, 0, 0, 0], image[0, 1, 0, 0] = -0.04, 1.04  # inside the tolerance
    with torch.inference_mode():
        feats = model(image)
        same = model(image.float())
    assert feats.descriptors.dtype == torch.float32
    assert torch.isfinite(feats.descriptors).all()
    torch.testing.assert_close(feats.descriptors, same.descriptors)
    image[0, 2, 0, 0] = 1.0 + 2 * IMAGE_RANGE_TOLERANCE
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        model(image)


def test_dense_features_validation() -> None:
    with pytest.raises(ValueError, match="descriptors"):
        DenseFeatures(torch.zeros(4, 8, 8), stride=1)
    with pytest.raises(ValueError, match="stride"):
        DenseFeatures(torch.zeros(1, 4, 8, 8), stride=0)
    with pytest.raises(ValueError, match="scores"):
        DenseFeatures(torch.zeros(1, 4, 8, 8), stride=1, scores=torch.zeros(1, 2, 8, 8))
    feats = DenseFeatures(torch.zeros(1, 4, 8, 8), stride=8)
    with pytest.raises(AttributeError):
        feats.stride = 1  # type: ignore[misc]


# --------------------------------------------------------------------------- weights resolver


def test_default_cache_dir_honours_xdg(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert default_cache_dir() == tmp_path / "stdloc" / "weights"
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert default_cache_dir() == Path.home() / ".cache" / "stdloc" / "weights"


def test_known_weights_table() -> None:
    assert set(ALIKE_NAMES) <= set(KNOWN_WEIGHTS)
    for name in ALIKE_NAMES:
        info = KNOWN_WEIGHTS[name]
        assert info.filename == f"{name}.pth"
        assert info.url == f"https://github.com/Shiaoming/ALIKE/raw/main/models/{name}.pth"
        assert len(info.sha256) == 64


def test_shared_weights_match_known_checksums(shared_weights_dir: Path) -> None:
    for name in ALIKE_NAMES:
        digest = file_sha256(shared_weights_dir / f"{name}.pth")
        assert digest == KNOWN_WEIGHTS[name].sha256


def test_resolver_order_explicit_env_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    explicit, env_dir, cache = tmp_path / "mine.pth", tmp_path / "env", tmp_path / "cache"
    table = {
        "toy": WeightsInfo(
            "toy.pth", "file:///nonexistent/toy.pth", _write(env_dir / "toy.pth", b"w")
        )
    }
    _write(cache / "toy.pth", b"w")
    _write(explicit, b"anything: explicit files are not verified")
    monkeypatch.setenv("STDLOC_WEIGHTS_DIR", str(env_dir))
    kw = {"cache_dir": cache, "known_weights": table, "allow_download": False}

    assert resolve_weights("toy", explicit, **kw) == explicit
    assert resolve_weights("toy", str(explicit), **kw) == explicit
    assert resolve_weights("toy", **kw) == env_dir / "toy.pth"
    (env_dir / "toy.pth").unlink()
    assert resolve_weights("toy", **kw) == cache / "toy.pth"
    monkeypatch.delenv("STDLOC_WEIGHTS_DIR")
    assert resolve_weights("toy", **kw) == cache / "toy.pth"
    # Names without a table entry are found locally as <name>.pth, unverified.
    _write(cache / "custom.pth", b"c")
    assert resolve_weights("custom", cache_dir=cache) == cache / "custom.pth"


def test_explicit_path_must_exist(tmp_path: Path) -> None:
    missing = tmp_path / "nope.pth"
    with pytest.raises(FileNotFoundError, match="nope.pth"):
        resolve_weights("alike-t", missing, cache_dir=tmp_path)
    with pytest.raises(FileNotFoundError, match="nope.pth"):
        create_extractor("alike-t", weights=missing)


def test_offline_error_names_everything(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    env_dir = tmp_path / "env"
    env_dir.mkdir()
    monkeypatch.setenv("STDLOC_WEIGHTS_DIR", str(env_dir))
    monkeypatch.setenv("STDLOC_OFFLINE", "1")
    with pytest.raises(WeightsNotFoundError) as info:
        resolve_weights("alike-n", cache_dir=tmp_path / "cache")
    assert isinstance(info.value, FileNotFoundError)
    msg = str(info.value)
    for part in (
        "alike-n.pth",
        str(env_dir / "alike-n.pth"),
        str(tmp_path / "cache" / "alike-n.pth"),
        "STDLOC_WEIGHTS_DIR",
        "STDLOC_OFFLINE",
        KNOWN_WEIGHTS["alike-n"].url,
        "weights=",
    ):
        assert part in msg, f"{part!r} missing from: {msg}"

    monkeypatch.delenv("STDLOC_OFFLINE")
    monkeypatch.delenv("STDLOC_WEIGHTS_DIR")
    with pytest.raises(WeightsNotFoundError, match="allow_download=False") as info:
        create_extractor("alike-n", allow_download=False, cache_dir=tmp_path / "cache")
    assert "STDLOC_WEIGHTS_DIR: not set" in str(info.value)


def test_download_failure_is_reported(tmp_path: Path, no_weights_env: None) -> None:
    url = (tmp_path / "missing.pth").as_uri()
    table = {"toy": WeightsInfo("toy.pth", url, "0" * 64)}
    with pytest.raises(WeightsNotFoundError, match="failed") as info:
        resolve_weights("toy", cache_dir=tmp_path / "cache", known_weights=table)
    assert url in str(info.value)
    assert not (tmp_path / "cache" / "toy.pth").exists()


def test_download_verifies_and_caches(tmp_path: Path, no_weights_env: None) -> None:
    data = os.urandom(3 * (1 << 20) + 17)  # several read chunks
    source = tmp_path / "remote" / "toy.pth"
    table = {"toy": WeightsInfo("toy.pth", source.as_uri(), _write(source, data))}
    cache = tmp_path / "cache"

    path = resolve_weights("toy", cache_dir=cache, known_weights=table, allow_download=True)
    assert path == cache / "toy.pth"
    assert path.read_bytes() == data
    assert sorted(p.name for p in cache.iterdir()) == ["toy.pth"]  # no temp files left
    source.unlink()  # a second call must use the cache, not download
    assert resolve_weights("toy", cache_dir=cache, known_weights=table) == path


def test_download_checksum_mismatch_discards_file(tmp_path: Path, no_weights_env: None) -> None:
    source = tmp_path / "remote" / "toy.pth"
    _write(source, b"tampered")
    table = {"toy": WeightsInfo("toy.pth", source.as_uri(), "ab" * 32)}
    cache = tmp_path / "cache"
    with pytest.raises(WeightsChecksumError, match="ab" * 32):
        resolve_weights("toy", cache_dir=cache, known_weights=table)
    assert list(cache.iterdir()) == []


def test_local_checksum_mismatch(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    good = b"good weights"
    source = tmp_path / "remote" / "toy.pth"
    table = {"toy": WeightsInfo("toy.pth", source.as_uri(), _write(source, good))}
    cache, env_dir = tmp_path / "cache", tmp_path / "env"

    # A corrupt cached file is ignored and replaced by a fresh verified download ...
    _write(cache / "toy.pth", b"corrupt")
    assert resolve_weights("toy", cache_dir=cache, known_weights=table).read_bytes() == good
    # ... or reported when downloads are off.
    _write(cache / "toy.pth", b"corrupt")
    with pytest.raises(WeightsNotFoundError, match="SHA-256 mismatch"):
        resolve_weights("toy", cache_dir=cache, known_weights=table, allow_download=False)
    # A wrong file in STDLOC_WEIGHTS_DIR is an error, unless verification is off.
    _write(env_dir / "toy.pth", b"wrong")
    monkeypatch.setenv("STDLOC_WEIGHTS_DIR", str(env_dir))
    with pytest.raises(WeightsChecksumError, match="STDLOC_WEIGHTS_DIR"):
        resolve_weights("toy", cache_dir=cache, known_weights=table)
    assert resolve_weights("toy", cache_dir=cache, known_weights=table, verify=False) == (
        env_dir / "toy.pth"
    )
