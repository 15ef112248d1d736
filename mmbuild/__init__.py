"""mmbuild: build 3D morphable models from textured face scans by UV-space image warping.

Pipeline (data flows one way): ``io`` -> ``placement`` / ``unwrap`` -> ``rasterise`` ->
correspondence (``tps``, ``flow``) -> ``resample`` -> ``model`` -> ``export``.
"""

import logging

from mmbuild.errors import InputError, MmbuildError
from mmbuild.mesh import TexturedMesh

__version__ = "0.1.0"
__all__ = ["InputError", "MmbuildError", "TexturedMesh", "__version__"]

logging.getLogger(__name__).addHandler(logging.NullHandler())
