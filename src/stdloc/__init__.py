"""stdloc: visual camera relocalization with Feature Gaussian Splatting (STDLoc).

Importing this package needs neither CUDA nor the optional extras (gsplat, kornia);
those are imported lazily where they are used.
"""

from stdloc.cameras import Camera

__version__ = "0.1.0"

__all__ = ["Camera", "__version__"]
