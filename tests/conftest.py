import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


@pytest.fixture(scope="session")
def gl_rasteriser():
    """One real moderngl rasteriser (headless EGL) shared by the session."""
    from mmbuild.uv.rasterise import UVRasteriser

    r = UVRasteriser()
    yield r
    r.release()


def require_data(*parts):
    path = DATA.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"real data not available: {path} is missing (the ../shared/data folder)")
    return path
