"""Real spherical harmonics up to degree 3, evaluated as in 3D Gaussian Splatting."""

from __future__ import annotations

import torch

from stdloc.spherical_harmonics import SH_C0

__all__ = ["SH_C0", "eval_sh"]

_C1 = 0.4886025119029199
_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005,
       -1.0925484305920792, 0.5462742152960396)
_C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154,
       -0.4570457994644658, 1.445305721320277, -0.5900435899266435)


def _basis(dirs: torch.Tensor, degree: int) -> list[torch.Tensor]:
    """SH basis values for unit directions # [N, 3] -> list of (degree+1)^2 tensors # [N]."""
    x, y, z = dirs.unbind(-1)
    out = [torch.full_like(x, SH_C0)]
    if degree >= 1:
        out += [-_C1 * y, _C1 * z, -_C1 * x]
    if degree >= 2:
        xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
        out += [_C2[0] * xy, _C2[1] * yz, _C2[2] * (2 * zz - xx - yy), _C2[3] * xz,
                _C2[4] * (xx - yy)]
    if degree >= 3:
        out += [
            _C3[0] * y * (3 * xx - yy),
            _C3[1] * xy * z,
            _C3[2] * y * (4 * zz - xx - yy),
            _C3[3] * z * (2 * zz - 3 * xx - 3 * yy),
            _C3[4] * x * (4 * zz - xx - yy),
            _C3[5] * z * (xx - yy),
            _C3[6] * x * (xx - 3 * yy),
        ]
    return out


def eval_sh(sh: torch.Tensor, dirs: torch.Tensor, degree: int | None = None) -> torch.Tensor:
    """Colour from SH coefficients for viewing directions, plus 0.5, clamped at 0 (as 3DGS).

    Args:
        sh: coefficients. # [N, K, 3]
        dirs: unit directions from the camera centre to each Gaussian. # [N, 3]
        degree: highest degree used (default: all that ``sh`` holds).

    Returns:
        RGB colours. # [N, 3]
    """
    max_degree = int(round(sh.shape[1] ** 0.5)) - 1
    degree = max_degree if degree is None else min(degree, max_degree)
    basis = torch.stack(_basis(dirs, degree), -1)  # [N, k]
    k = basis.shape[-1]
    rgb = (basis[:, :, None] * sh[:, :k]).sum(1)
    return torch.clamp_min(rgb + 0.5, 0.0)
