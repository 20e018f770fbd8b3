"""A synthetic indoor benchmark room with exact ground truth.

The room is an axis-aligned box (walls, floor, ceiling) with a few axis-aligned boxes standing on
the floor. Every planar face is split into cells of at most ``max_cell_size`` metres, and each
cell shows a crop of a photograph that scikit-image ships offline (tinted, flipped, mip-mapped),
so surfaces are richly textured at any rendering resolution. Views are rendered by exact ray
casting (analytic ray/plane and ray/box intersection through pixel centres at +0.5), not by
Gaussians, so images, depth maps and poses are exact ground truth.

World frame: metres, +z up, floor at ``z = 0``, room centred on ``x = y = 0``. Cameras follow
:mod:`stdloc.cameras` (OpenCV axes, world-to-camera ``w2c``).

:func:`generate` writes a dataset that :func:`stdloc.data.colmap.read_colmap` (or
:func:`load_synthetic`) reads::

    out_dir/images/{train,test}/0000.png     RGB uint8
    out_dir/depths/{train,test}/0000.npy     camera z, float32, metres
    out_dir/sparse/0/                         COLMAP model (PINHOLE), all frames + surface points
    out_dir/train.txt, out_dir/test.txt      split lists (one image name per line)
    out_dir/synthetic.json                   format version, config, layout (written last)

Everything is deterministic given :attr:`SyntheticConfig.seed`: one ``numpy`` Generator is
created from it and drawn from in a fixed order (layout and textures, then trajectories, then
points), so the same config gives byte-identical files.

Modules: ``config`` (:class:`SyntheticConfig`), ``textures`` (the photo atlas), ``room`` (box
placement, faces, the ray caster :class:`SyntheticRoom`), ``trajectories`` (the cameras and the
surface points) and ``dataset`` (:func:`generate`, :func:`is_complete`, :func:`load_synthetic`).
"""

from stdloc.data.synthetic.config import SyntheticConfig
from stdloc.data.synthetic.dataset import (
    FORMAT_NAME,
    FORMAT_VERSION,
    generate,
    is_complete,
    load_synthetic,
)
from stdloc.data.synthetic.room import SyntheticRoom, render_view
from stdloc.data.synthetic.textures import TEXTURE_IMAGES
from stdloc.data.synthetic.trajectories import room_point_cloud, synthetic_cameras

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "TEXTURE_IMAGES",
    "SyntheticConfig",
    "SyntheticRoom",
    "generate",
    "is_complete",
    "load_synthetic",
    "render_view",
    "room_point_cloud",
    "synthetic_cameras",
]
