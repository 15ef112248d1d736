"""The 68-point iBUG / Multi-PIE landmark scheme and a canonical 3D configuration.

Index groups follow the iBUG 300-W convention (0-based). "Right" and "left" are the
*subject's*: the subject's right lies at ``-x`` in mmbuild's canonical frame (y up,
+z towards the viewer, so a face looking down +z has its right side at -x, the left
of a frontal photograph).

=============  ========  ==============================================
group          indices   points
=============  ========  ==============================================
JAW            0-16      face contour, subject's right ear to left ear
RIGHT_BROW     17-21     outer to inner
LEFT_BROW      22-26     inner to outer
NOSE_BRIDGE    27-30     nasion to nose tip (30)
NOSE_BASE      31-35     right alar base, subnasale (33), left alar base
RIGHT_EYE      36-41     outer corner (36), upper lid, inner corner (39), lower lid
LEFT_EYE       42-47     inner corner (42), upper lid, outer corner (45), lower lid
OUTER_LIP      48-59     right corner (48), upper border, left corner (54), lower border
INNER_LIP      60-67     right inner corner (60), upper, left inner corner (64), lower
=============  ========  ==============================================
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "N_LANDMARKS",
    "JAW",
    "RIGHT_BROW",
    "LEFT_BROW",
    "NOSE_BRIDGE",
    "NOSE_BASE",
    "RIGHT_EYE",
    "LEFT_EYE",
    "OUTER_LIP",
    "INNER_LIP",
    "GROUPS",
    "NOSE_TIP",
    "MIRROR_68",
    "canonical_68",
]

N_LANDMARKS = 68

JAW = range(0, 17)
RIGHT_BROW = range(17, 22)
LEFT_BROW = range(22, 27)
NOSE_BRIDGE = range(27, 31)
NOSE_BASE = range(31, 36)
RIGHT_EYE = range(36, 42)
LEFT_EYE = range(42, 48)
OUTER_LIP = range(48, 60)
INNER_LIP = range(60, 68)

#: Every group by name, in index order.
GROUPS = {
    "jaw": JAW, "right_brow": RIGHT_BROW, "left_brow": LEFT_BROW, "nose_bridge": NOSE_BRIDGE,
    "nose_base": NOSE_BASE, "right_eye": RIGHT_EYE, "left_eye": LEFT_EYE,
    "outer_lip": OUTER_LIP, "inner_lip": INNER_LIP,
}

NOSE_TIP = 30


def _mirror() -> np.ndarray:
    m = np.arange(N_LANDMARKS)
    pairs = [(i, 16 - i) for i in range(8)]                     # jaw, 8 is the chin
    pairs += [(17 + i, 26 - i) for i in range(5)]              # brows
    pairs += [(31, 35), (32, 34)]                               # nose base, 33 subnasale
    pairs += [(36, 45), (37, 44), (38, 43), (39, 42), (40, 47), (41, 46)]   # eyes
    pairs += [(48, 54), (49, 53), (50, 52), (55, 59), (56, 58)]             # outer lip
    pairs += [(60, 64), (61, 63), (65, 67)]                                 # inner lip
    for i, j in pairs:
        m[i], m[j] = j, i
    m.setflags(write=False)
    return m


#: ``MIRROR_68[i]`` is the bilateral counterpart of landmark ``i`` (midline points map to
#: themselves): mirroring a face ``x -> -x`` maps landmark array ``L`` to ``L'`` with
#: ``L'[i] = L[MIRROR_68[i]] * (-1, 1, 1)``.
MIRROR_68 = _mirror()

# The subject's right half and the midline of the canonical configuration (mm): the
# landmarks of the mean face of mmbuild.datasets.synth, ``evaluate(LANDMARK_ST)`` rounded to 0.01
# mm (the rows with x <= 0); the left half is their mirror image. Regenerate these rows
# whenever the synthetic mean face changes (tests/datasets/test_synth.py checks the agreement).
# --- generated: canonical-68 ---
_RIGHT_AND_MIDLINE = {
    0: (-72.60, 34.00, -2.54),
    1: (-72.94, 14.00, -1.27),
    2: (-70.67, -6.00, 2.47),
    3: (-64.71, -27.00, 8.52),
    4: (-55.67, -49.50, 16.49),
    5: (-44.41, -63.10, 31.10),
    6: (-32.35, -71.59, 44.53),
    7: (-18.36, -76.91, 56.51),
    8: (0.00, -78.50, 62.21),
    17: (-57.86, 56.07, 39.03),
    18: (-48.73, 59.59, 48.73),
    19: (-37.75, 61.31, 55.97),
    20: (-26.21, 60.49, 61.74),
    21: (-13.99, 57.87, 65.80),
    27: (0.00, 38.00, 65.98),
    28: (0.00, 27.00, 72.12),
    29: (0.00, 16.00, 78.50),
    30: (0.00, 1.25, 89.11),
    31: (-12.96, -10.40, 72.02),
    32: (-6.28, -12.00, 71.77),
    33: (0.00, -13.00, 72.10),
    36: (-46.51, 34.30, 46.84),
    37: (-38.01, 40.26, 52.70),
    38: (-28.52, 40.64, 56.47),
    39: (-18.28, 32.50, 56.94),
    40: (-28.11, 30.38, 55.65),
    41: (-37.87, 30.68, 52.51),
    48: (-26.29, -35.29, 62.23),
    49: (-17.87, -28.46, 70.62),
    50: (-7.07, -24.24, 73.47),
    51: (0.00, -25.07, 74.22),
    57: (0.00, -43.80, 71.24),
    58: (-8.52, -43.03, 70.70),
    59: (-17.42, -40.53, 68.84),
    60: (-23.76, -34.90, 63.89),
    61: (-11.55, -32.99, 71.47),
    62: (0.00, -32.60, 73.40),
    66: (0.00, -34.20, 73.24),
    67: (-11.54, -34.42, 71.44),
}
# --- end generated ---


def _build() -> np.ndarray:
    out = np.full((N_LANDMARKS, 3), np.nan)
    for i, p in _RIGHT_AND_MIDLINE.items():
        out[i] = p
        out[MIRROR_68[i]] = (-p[0], p[1], p[2])
    if np.isnan(out).any():
        missing = np.flatnonzero(np.isnan(out).any(axis=1)).tolist()
        raise RuntimeError(f"canonical landmark table is incomplete: {missing}")
    out.setflags(write=False)
    return out


_CANONICAL = None


def canonical_68() -> np.ndarray:
    """The canonical 3D configuration of the 68 landmarks.

    An average adult face in millimetres, y up, +z towards the viewer, the origin near
    the head centre (within 6 mm of the axis of a vertical cylinder fitted through the
    landmarks; the nose tip is 89 mm in front of it), exactly bilaterally symmetric
    (``canonical_68()[MIRROR_68] * (-1, 1, 1)`` equals ``canonical_68()``). Outer eye
    corners (exocanthia) are 93 mm apart, inner corners 37 mm, mouth corners 53 mm, the
    contour's ends (0, 16) 145 mm and its points 4 and 12 (near the jaw angles) 111 mm;
    the nose tip (30) is the most forward point, the contour (0-16) wraps back round the
    cheeks to z ~ 0 beside the ears. It is the landmark set of the mean face of
    :mod:`mmbuild.datasets.synth` (``evaluate(LANDMARK_ST)``), rounded to 0.01 mm; a similarity
    Procrustes fit to the ICT-FaceKit neutral face's 68 landmarks leaves 3.1 mm RMS.

    Returns
    -------
    (68, 3) float64
        A fresh (writeable) copy.
    """
    global _CANONICAL
    if _CANONICAL is None:
        _CANONICAL = _build()
    return _CANONICAL.copy()
