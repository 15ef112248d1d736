"""02 — Coope's least-squares circle / sphere fit and the placement it gives a scan.

Points on a known circle and sphere (with noise) are fitted, then a posed synthetic face is
placed: rotated onto the canonical 68-landmark configuration by similarity Procrustes and
translated so that the cylinder through its landmarks has its axis on y.

    python examples/02_coope_placement.py
"""

import argparse

import numpy as np

from mmbuild.uv.placement import fit_circle, fit_sphere, place
from mmbuild.datasets.synth.faces import make_face


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true")
    p.parse_args(argv)
    rng = np.random.default_rng(0)

    a = rng.uniform(-1.0, 1.0, 68)  # a frontal arc, as face landmarks are
    pts = np.stack([12.0 + 85.0 * np.cos(a), -4.0 + 85.0 * np.sin(a)], 1) + rng.normal(0, 0.5, (68, 2))
    c = fit_circle(pts)
    print(f"circle: centre {c.center.round(2)} (true [12, -4]), radius {c.radius:.2f} (true 85), rms {c.rms:.2f}")

    d = rng.standard_normal((68, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    s = fit_sphere(np.array([1.0, 2.0, 3.0]) + 90.0 * d + rng.normal(0, 0.5, (68, 3)))
    print(f"sphere: centre {s.center.round(2)} (true [1, 2, 3]), radius {s.radius:.2f} (true 90)")

    face = make_face(n_vertices=8000, pose="random", seed=5)
    pl = place(face.mesh, projection="cylindrical")
    err = np.degrees(np.arccos(np.clip((np.trace(pl.rotation @ face.rotation) - 1) / 2, -1, 1)))
    print(f"face placement: {pl.method}, rotation error vs ground truth {err:.2f} deg, "
          f"cylinder radius {pl.radius:.1f} mm")


if __name__ == "__main__":
    main()
