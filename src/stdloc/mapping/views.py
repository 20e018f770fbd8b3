"""Training views and their feature targets, with memory bounded by one view at a time.

* :class:`TrainView`: one image at the working resolution as **uint8** (4x smaller than
  float32; :attr:`TrainView.image` gives float32 in [0, 1] on demand), held on the host or,
  with a cache folder, in a ``.npy`` file there read back when the view is used, so the
  host holds the images of a step only, however many views there are. A training step
  moves only its own view to the training device.
* :func:`compute_feature_targets`: the extractor's feature map of every view, computed once.
  With a cache folder the maps are written there as float16 ``.npy`` files and returned as
  :class:`FeatureTargets`, a sequence that reads one map from disk when indexed, so the
  host holds one map at a time however many views there are (the page cache, not the
  process, keeps recently read files). Without a cache folder they stay in memory.
* :func:`mapping_memory`: the estimate ``stdloc map`` prints before training, and
  :func:`check_memory` the refusal when it cannot fit.

Shapes: images ``[H, W, 3]``, feature maps ``[h, w, D]`` with ``h = ceil(H / stride)``.
"""

from __future__ import annotations

import hashlib
import logging
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, overload

import numpy as np
import torch
from PIL import Image

from stdloc.atomic import atomic_write
from stdloc.cameras import Camera
from stdloc.data.frames import Frame
from stdloc.features import DenseExtractor
from stdloc.imageio import read_rgb
from stdloc.progress import progress_bar

__all__ = ["FeatureTargets", "PerViewMaps", "TrainView", "check_memory",
           "compute_feature_targets", "evenly_spaced", "load_views", "mapping_memory",
           "masked_prediction", "target_sizes"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class TrainView:
    """One image at the working resolution.

    Attributes:
        name: frame name.
        camera: intrinsics rescaled to the working resolution and the pose.
        source: the RGB pixels on the host # [H, W, 3] uint8, or the ``.npy`` file holding
            them (:func:`load_views` with a cache folder), read at each use.
        image_path: the source file (the feature-cache key).
        mask: valid pixels (None: all), from the frame's mask file; excluded pixels do not
            enter the RGB and feature losses nor the detector targets. # [H, W] bool
    """

    name: str
    camera: Camera
    source: torch.Tensor | Path
    image_path: Path
    mask: torch.Tensor | None = None

    @property
    def in_memory(self) -> bool:
        """Whether the pixels are held in memory (else read from :attr:`source` at each use)."""
        return isinstance(self.source, torch.Tensor)

    @property
    def pixels(self) -> torch.Tensor:
        """RGB on the host. # [H, W, 3] uint8"""
        if isinstance(self.source, torch.Tensor):
            return self.source
        pixels = _read_npy(self.source, np.uint8, (self.camera.height, self.camera.width, 3))
        if pixels is None:
            raise RuntimeError(f"{self.source}: the cached image of view {self.name!r} is "
                               "missing or damaged (it was written when the views were "
                               "loaded); rerun the stage to load it again")
        return pixels

    @property
    def image(self) -> torch.Tensor:
        """RGB in [0, 1] (a new float32 tensor on the host). # [H, W, 3]"""
        return self.pixels.float().div_(255.0)

    def image_on(self, device: torch.device | str) -> torch.Tensor:
        """RGB in [0, 1] on ``device``, converted there. # [H, W, 3] float32"""
        return self.pixels.to(device, non_blocking=True).float().div_(255.0)


def _working_camera(camera: Camera, longest_edge: int | None) -> Camera:
    """``camera`` at the working resolution (unchanged if ``longest_edge`` is None)."""
    return camera if longest_edge is None else camera.with_longest_edge(longest_edge)


def _load_pixels(frame: Frame, camera: Camera) -> torch.Tensor:
    """The frame's image as uint8 RGB at ``camera``'s size. -> # [H, W, 3]"""
    im = Image.fromarray(read_rgb(frame.image_path))  # as displayed: EXIF orientation applied
    frame.camera.check_image_size(*im.size, what=f"image {frame.image_path}")
    if im.size != (camera.width, camera.height):
        im = im.resize((camera.width, camera.height), Image.Resampling.BICUBIC)
    return torch.from_numpy(np.array(im, dtype=np.uint8))


def _cached_pixels(frame: Frame, camera: Camera, cache_dir: Path) -> Path:
    """The ``.npy`` file holding ``frame``'s uint8 image at ``camera``'s size, written if absent."""
    path = _cache_path(cache_dir, "images", frame.name, camera, Path(frame.image_path))
    if not _npy_matches(path, np.uint8, (camera.height, camera.width, 3)):
        _write_npy(path, _load_pixels(frame, camera).numpy())
    return path


def evenly_spaced(frames: Sequence[Frame], num: int) -> list[Frame]:
    """At most ``num`` of ``frames``, evenly spaced, in order (views to evaluate)."""
    if len(frames) <= num:
        return list(frames)
    return [frames[i] for i in np.linspace(0, len(frames) - 1, num).round().astype(int)]


def load_views(frames: Sequence[Frame], longest_edge: int | None,
               cache_dir: Path | None = None) -> list[TrainView]:
    """Load and resize every frame's image once (uint8), with K rescaled to match.

    Args:
        frames: the frames (any split).
        longest_edge: working resolution (None: native).
        cache_dir: where to keep the resized images as ``.npy`` files (reused when present);
            the views then read them at each use instead of holding them. None: in memory.

    Returns:
        One :class:`TrainView` per frame, in order.
    """
    from stdloc.data.preprocess import load_mask

    views = []
    for f in frames:
        cam = _working_camera(f.camera, longest_edge)
        mask = (load_mask(f, (cam.width, cam.height))
                if getattr(f, "mask_path", None) is not None else None)
        source = (_load_pixels(f, cam) if cache_dir is None
                  else _cached_pixels(f, cam, cache_dir))
        views.append(TrainView(f.name, cam, source, Path(f.image_path), mask))
    return views


def masked_prediction(pred: torch.Tensor, target: torch.Tensor,
                      mask: torch.Tensor | None) -> torch.Tensor:
    """``pred`` with excluded pixels replaced by the (detached) target.

    Excluded pixels then add nothing to L1 and their gradient is zero; losses keep their
    normalisation by the full pixel count.

    Args:
        pred: rendered map. # [H, W, C]
        target: its target. # [H, W, C]
        mask: valid pixels, at the image resolution # [H', W'] (nearest-resized to H, W).
    """
    if mask is None:
        return pred
    mask = mask.to(pred.device)
    if tuple(mask.shape) != tuple(pred.shape[:2]):
        mask = torch.nn.functional.interpolate(mask[None, None].float(), size=pred.shape[:2],
                                               mode="nearest-exact")[0, 0] > 0.5
    return torch.where(mask[..., None], pred, target.detach().to(pred.dtype))


# -- feature targets ------------------------------------------------------------------------------


def _cache_path(cache_dir: Path, kind: str, name: str, camera: Camera,
                image_path: Path) -> Path:
    """Cache file of one view: keyed by name, working size, ``kind`` and the file's stamp."""
    st = image_path.stat()
    key = f"{name}|{camera.width}x{camera.height}|{kind}|{st.st_size}|{st.st_mtime_ns}"
    digest = hashlib.sha1(key.encode()).hexdigest()[:20]
    return cache_dir / kind / f"{digest}.npy"


def _feature_cache_path(cache_dir: Path, view: TrainView, extractor_name: str) -> Path:
    """Cache file of one view's features (one folder per extractor)."""
    return _cache_path(cache_dir, f"features-{extractor_name}", view.name, view.camera,
                       view.image_path)


def _npy_matches(path: Path, dtype: type, shape: tuple[int, ...]) -> bool:
    """Whether ``path`` is a ``.npy`` file of this dtype and shape (its header only is read)."""
    if not path.is_file():
        return False
    try:
        arr = np.load(path, mmap_mode="r", allow_pickle=False)
    except (OSError, ValueError):
        return False
    return arr.dtype == dtype and arr.shape == shape


def _read_npy(path: Path, dtype: type, shape: tuple[int, ...] | None) -> torch.Tensor | None:
    """A cached array of this dtype (and shape, unless None), or None if absent or wrong."""
    if not path.is_file():
        return None
    try:
        arr = np.load(path, allow_pickle=False)
    except (OSError, ValueError):
        logger.warning("ignoring unreadable cache file %s", path)
        return None
    if arr.dtype != dtype or (shape is not None and arr.shape != shape):
        return None
    return torch.from_numpy(arr)


def _read_cached(path: Path, shape: tuple[int, int, int] | None) -> torch.Tensor | None:
    """A cached float16 feature map, or None if absent or of the wrong shape."""
    feats = _read_npy(path, np.float16, shape)
    return feats if feats is None or feats.ndim == 3 else None


def _write_npy(path: Path, array: np.ndarray) -> None:
    """Atomically write ``array`` as a ``.npy`` file."""
    atomic_write(path, lambda f: np.save(f, array, allow_pickle=False))


@torch.inference_mode()
def _extract(extractor: DenseExtractor, image: torch.Tensor) -> torch.Tensor:
    """Dense features of one image [H, W, 3] -> # [h, w, D] float16 (L2-normalised)."""
    param = next(extractor.parameters(), None)
    x = image.permute(2, 0, 1)[None]
    if param is not None:
        x = x.to(param.device)
    desc = extractor(x).descriptors[0]  # [D, h, w]
    return desc.permute(1, 2, 0).to("cpu", torch.float16).contiguous()


class PerViewMaps(Sequence[torch.Tensor]):
    """A sequence of one map per view, each built when indexed (a new tensor); a slice is
    the same kind of sequence over those views. Subclasses give ``__len__``, ``_item`` and
    ``_subset``."""

    def __len__(self) -> int:
        raise NotImplementedError

    def _item(self, index: int) -> torch.Tensor:
        raise NotImplementedError

    def _subset(self, index: slice) -> PerViewMaps:
        raise NotImplementedError

    @overload
    def __getitem__(self, index: int) -> torch.Tensor: ...

    @overload
    def __getitem__(self, index: slice) -> PerViewMaps: ...

    def __getitem__(self, index: int | slice) -> torch.Tensor | PerViewMaps:
        return self._subset(index) if isinstance(index, slice) else self._item(index)

    def __iter__(self) -> Iterator[torch.Tensor]:
        for i in range(len(self)):
            yield self._item(i)


class FeatureTargets(PerViewMaps):
    """Feature maps in ``.npy`` files, read one at a time when indexed (host, float16).

    Attributes:
        paths: one file per view.
        shapes: each map's ``(h, w, D)`` (known without reading the file).
    """

    def __init__(self, paths: Sequence[Path], shapes: Sequence[tuple[int, int, int]]) -> None:
        if len(paths) != len(shapes):
            raise ValueError(f"FeatureTargets: {len(paths)} paths but {len(shapes)} shapes")
        self.paths = list(paths)
        self.shapes = [tuple(s) for s in shapes]

    def __len__(self) -> int:
        return len(self.paths)

    def _subset(self, index: slice) -> FeatureTargets:
        return FeatureTargets(self.paths[index], self.shapes[index])

    def _item(self, index: int) -> torch.Tensor:
        path = self.paths[index]
        feats = _read_cached(path, self.shapes[index])
        if feats is None:
            raise RuntimeError(f"{path}: the cached feature map is missing or damaged (it "
                               "was written at the start of this mapping stage); rerun the "
                               "stage to extract it again")
        return feats


def target_sizes(targets: Sequence[torch.Tensor]) -> list[tuple[int, int]]:
    """Each feature map's ``(h, w)``, without reading :class:`FeatureTargets` files."""
    if isinstance(targets, FeatureTargets):
        return [(s[0], s[1]) for s in targets.shapes]
    return [tuple(t.shape[:2]) for t in targets]


def compute_feature_targets(
    extractor: DenseExtractor,
    views: Sequence[TrainView],
    cache_dir: Path | None = None,
    progress: bool = False,
) -> Sequence[torch.Tensor]:
    """The extractor's feature map of every view, computed once (or read from the cache).

    Args:
        extractor: the dense extractor (eval mode).
        views: the views at the working resolution.
        cache_dir: where to keep ``.npy`` float16 maps; the result then reads them back one
            at a time (:class:`FeatureTargets`). None: all maps in memory.
        progress: show a progress bar.

    Returns:
        One L2-normalised float16 map per view, on the host. # [h, w, D]
    """
    stride, dim = extractor.stride, extractor.descriptor_dim
    in_memory: list[torch.Tensor] = []
    paths, shapes = [], []
    hits = 0
    for view in progress_bar(views, desc="features", enabled=progress, leave=False):
        shape = (math.ceil(view.camera.height / stride), math.ceil(view.camera.width / stride),
                 dim)
        path = (_feature_cache_path(cache_dir, view, extractor.name)
                if cache_dir is not None else None)
        if path is not None and _npy_matches(path, np.float16, shape):
            hits += 1
        else:
            feats = _extract(extractor, view.image)
            if tuple(feats.shape) != shape:
                raise RuntimeError(f"{extractor.name} gave a {tuple(feats.shape)} map for a "
                                   f"{view.camera.width}x{view.camera.height} image, "
                                   f"expected {shape}")
            if path is None:
                in_memory.append(feats)
            else:
                _write_npy(path, feats.numpy())
        paths.append(path)
        shapes.append(shape)
    logger.info("feature targets: %d views (%d from the cache), %s", len(views), hits,
                "x".join(map(str, shapes[0])) if shapes else "-")
    if cache_dir is None:
        return in_memory
    return FeatureTargets(paths, shapes)


# -- memory -------------------------------------------------------------------------------------


#: Bytes per Gaussian and feature channel while training: the parameter, its gradient and
#: Adam's two moments, float32.
_TRAIN_BYTES = 4 * 4


def mapping_memory(views: Sequence[TrainView], feature_dim: int, num_points: int,
                   growth: float = 5.0) -> dict[str, Any]:
    """Estimated peak memory of training on ``views`` (bytes, rounded).

    ``host``: the uint8 images held in memory (none when the views read them from a cache
    folder), one float32 image and feature map in flight and the detector targets (an int32
    index per landmark projection, counted as one per 20 feature pixels, more than the
    scenes seen so far have); ``gaussians``: ``num_points x growth`` Gaussians (densification
    grew the demo room's 20k points 5x) with 59 + D float32 values each, their gradients
    and Adam state, on the training device. A rough guide, not a bound.
    """
    pixels = sum(v.camera.width * v.camera.height for v in views)
    largest = max((v.camera.width * v.camera.height for v in views), default=0)
    images = sum(3 * v.camera.width * v.camera.height for v in views if v.in_memory)
    in_flight = largest * (3 * 4 + feature_dim * (2 + 4 * 3))  # image, target, render, grads
    detector_targets = 4 * pixels // 20
    gaussians = int(num_points * growth) * (59 + feature_dim) * _TRAIN_BYTES
    return {"images": images, "in_flight": in_flight, "detector_targets": detector_targets,
            "gaussians": gaussians, "host": images + in_flight + detector_targets,
            "num_views": len(views)}


def _available_host_bytes() -> int | None:
    """MemAvailable from /proc/meminfo (None where unknown)."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except OSError:
        return None
    return None


def check_memory(estimate: dict[str, Any], device: torch.device) -> None:
    """Log the estimate; refuse (``MemoryError`` with advice) when it cannot fit.

    On the CPU the host part plus the Gaussians must fit in the available memory; on CUDA
    the Gaussians and the in-flight view must fit in the device's free memory.
    """
    gib = 2.0 ** 30
    host = estimate["host"] + (estimate["gaussians"] if device.type == "cpu" else 0)
    logger.info("estimated peak memory: host %.2f GiB (images %.2f, detector targets %.2f), "
                "Gaussians %.2f GiB on %s, for %d views", host / gib, estimate["images"] / gib,
                estimate["detector_targets"] / gib, estimate["gaussians"] / gib, device,
                estimate["num_views"])
    advice = ("lower the working resolution (--longest-edge), map fewer images, or use a "
              "machine with more memory")
    available = _available_host_bytes()
    if available is not None and host > available:
        raise MemoryError(f"mapping needs about {host / gib:.1f} GiB of host memory, "
                          f"{available / gib:.1f} GiB is available: {advice}")
    if device.type == "cuda":
        free, _ = torch.cuda.mem_get_info(device)
        need = estimate["gaussians"] + estimate["in_flight"]
        if need > free:
            raise MemoryError(f"mapping needs about {need / gib:.1f} GiB on {device}, "
                              f"{free / gib:.1f} GiB is free: {advice}")

