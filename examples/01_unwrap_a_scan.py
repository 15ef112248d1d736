"""01 — Unwrap one textured scan into contiguous UV shape and texture images.

A built-in synthetic face (its texture stored as a shuffled, non-contiguous atlas, like a
photo atlas) is placed by Coope's cylinder fit on its 68 landmarks, unwrapped cylindrically and
rasterised offscreen; the UV images and a preview PNG are written to OUT.

    python examples/01_unwrap_a_scan.py --out out/01
"""

import argparse
from pathlib import Path

from mmbuild.datasets.synth.faces import make_face
from mmbuild.uv.scan import save_uv_images, unwrap_scan


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=Path("out/01"))
    p.add_argument("--quick", action="store_true", help="small sizes (used by the tests)")
    args = p.parse_args(argv)

    face = make_face(n_vertices=8000 if args.quick else 50000, pose="random", seed=3, atlas="shuffled")
    images = unwrap_scan(face.mesh.replace(name="face"), projection="cylindrical",
                         size=256 if args.quick else 1024)
    files = save_uv_images(args.out, images)
    print(f"placement: {images.placement.method}, cylinder radius {images.placement.radius:.1f} mm")
    print(f"UV image {images.size}: {100 * images.mask.mean():.1f}% covered, "
          f"{100 * images.fold_fraction:.2f}% of faces folded")
    print("wrote", ", ".join(sorted(f.name for f in files.values())))


if __name__ == "__main__":
    main()
