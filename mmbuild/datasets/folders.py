"""Data sets on disk for demos, tests and benchmarks: the built-in synthetic faces."""

from __future__ import annotations

from pathlib import Path

from mmbuild.errors import InputError
from mmbuild.progress import progress

__all__ = ["write_synthetic"]


def write_synthetic(out, *, n=5, n_vertices=30000, seed=0, mouth_hole=False, noise_mm=0.0,
                    atlas="shuffled", quiet=False) -> list:
    """Write ``n`` built-in synthetic scans (OBJ + MTL + PNG + landmarks + ground truth)."""
    import numpy as np

    from mmbuild.datasets.synth.faces import make_face
    from mmbuild.io import save_landmarks, save_mesh_obj

    if not 1 <= int(n) <= 100000:
        raise InputError("n", f"must be between 1 and 100000 scans, got {n}")
    if not 1000 <= int(n_vertices) <= 5_000_000:
        raise InputError("n_vertices", f"must be between 1000 and 5000000, got {n_vertices}")
    if not (0 <= float(noise_mm) <= 10):
        raise InputError("noise_mm", f"must be between 0 and 10 mm, got {noise_mm}")
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise InputError(out, "exists and is not a folder") from None
    rng = np.random.default_rng(seed)
    paths = []
    for i in progress(not quiet)(range(n), desc="synth"):
        face = make_face(identity=rng.standard_normal(10) if i else None, n_vertices=n_vertices,
                         mouth_hole=mouth_hole, noise_mm=noise_mm, pose="random",
                         seed=int(rng.integers(2**31)), atlas=atlas)
        name = f"face_{i:03d}"
        mesh = face.mesh.replace(name=name)
        obj = out / f"{name}.obj"
        save_mesh_obj(obj, mesh)
        save_landmarks(out / f"{name}.ljson", mesh.landmarks)
        np.save(out / f"{name}.gt_st.npy", face.st)
        paths.append(obj)
    return paths
