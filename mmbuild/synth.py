"""Built-in synthetic textured faces with known ground-truth dense correspondence.

Every synthetic face is the image of one canonical parameter domain ``st`` under a
smooth closed-form map::

    st = (s, t)      s: horizontal angle around the vertical (y) axis in radians,
                        0 at the facial midline, + towards the subject's left (+x);
                     t: height in millimetres (0 at the nose tip of the mean face).

    evaluate(st, identity, expression) -> (x, y, z) in the canonical frame
                     (mm, y up, +z towards the viewer, origin near the head centre).

The map is a cylindrical relief ``r(s, t)`` (a head-like base plus nose, eye sockets,
eyes, brow ridges, cheekbones, lips, mouth line, chin...) followed by smooth
identity and expression displacement fields. Because features are defined at fixed
``st`` and the shape changes move them, **the same ``st`` is the same anatomical
point on every face**: the correspondence between any two synthetic scans is known
exactly, whatever their meshing. Texture (:func:`texture_color`) is also a function
of ``st``, so it sticks to the anatomy.

:func:`make_face` turns one face into a "scan": a fresh, randomly rotated, shifted and
jittered triangular lattice laid out nearly isometrically over the 3D surface (so the
vertex density is close to uniform), triangulated per scan (no two scans share a
topology or a vertex), an optional mouth hole cut along the inner lip lines, normal
noise, a rigid pose, and a texture atlas that is either contiguous or deliberately cut
into shuffled, rotated and flipped charts (like a photographic atlas).

Between-person variation (:func:`random_identity`) moves the face 3.4 mm RMS on average
(area-weighted; 1.9-5.0 mm for 90 % of people; 8 mm at the most-moved point, 13 mm for
1 in 20), close to the 3.3 mm of the ICT-FaceKit light-stage model.
"""

from __future__ import annotations

import hashlib
import logging
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.interpolate import CubicSpline
from scipy.ndimage import gaussian_filter1d
from scipy.spatial import Delaunay, cKDTree

from mmbuild.landmarks import MIRROR_68
from mmbuild.mesh import TexturedMesh, vertex_normals

__all__ = [
    "IDENTITY_NAMES",
    "EXPRESSION_NAMES",
    "N_IDENTITY",
    "N_EXPRESSION",
    "S_LIMIT",
    "T_RANGE",
    "LANDMARK_ST",
    "SynthFace",
    "s_limit",
    "in_domain",
    "inner_lip_lines",
    "evaluate",
    "surface_normals",
    "texture_color",
    "resolve_pose",
    "random_identity",
    "random_expression",
    "random_pose",
    "make_face",
    "make_database",
]

log = logging.getLogger(__name__)

# ---------------------------------------------------------------------------------------
# parameters
# ---------------------------------------------------------------------------------------

#: Identity components, each ~ N(0, 1) across people. The last three only change colour.
IDENTITY_NAMES = (
    "face_width", "face_length", "face_depth", "nose_projection", "nose_width", "nose_length",
    "eye_spacing", "eye_size", "lip_fullness", "mouth_width", "jaw_width", "chin",
    "brow_ridge", "cheekbones", "forehead_slope", "midface", "asymmetry",
    "skin_tone", "skin_redness", "iris_hair_colour",
)
N_IDENTITY = len(IDENTITY_NAMES)
_N_SHAPE = N_IDENTITY - 3

#: Expression components, each in [0, 1] (0 = neutral).
EXPRESSION_NAMES = ("jaw_open", "smile", "brow_raise", "lip_pucker")
N_EXPRESSION = len(EXPRESSION_NAMES)

_DEG = np.pi / 180.0
#: Largest ``|s|`` of the domain (radians).
S_LIMIT = 110.0 * _DEG
#: Height range ``(t_min, t_max)`` of the domain (mm): below the chin to the hair.
T_RANGE = (-100.0, 115.0)
_T_MID = 10.0
_R_ARC = 66.0          # mm per radian used to express widths of features in mm


def s_limit(t: np.ndarray) -> np.ndarray:
    """Half-width ``s_max(t)`` of the parameter domain (radians), shape of ``t``."""
    u = (np.asarray(t, dtype=np.float64) - _T_MID) / 105.0
    return S_LIMIT - 28.0 * _DEG * u ** 4


def in_domain(st: np.ndarray) -> np.ndarray:
    """Whether canonical coordinates lie in the face domain.

    Parameters
    ----------
    st : (k, 2) float64

    Returns
    -------
    (k,) bool
    """
    st = np.asarray(st, dtype=np.float64)
    s, t = st[:, 0], st[:, 1]
    return (t >= T_RANGE[0]) & (t <= T_RANGE[1]) & (np.abs(s) <= s_limit(t))


# ---------------------------------------------------------------------------------------
# small smooth building blocks
# ---------------------------------------------------------------------------------------

class _Profile:
    """A C2 cubic spline through ``(x, y)`` knots, flat (zero slope) at and beyond both ends."""

    def __init__(self, knots):
        k = np.asarray(sorted(knots), dtype=np.float64)
        self.lo, self.hi = k[0, 0], k[-1, 0]
        self.f = CubicSpline(k[:, 0], k[:, 1], bc_type="clamped")

    def __call__(self, x):
        return self.f(np.clip(x, self.lo, self.hi))


def _g(x, x0, sx):
    return np.exp(-0.5 * ((x - x0) / sx) ** 2)


def _g2(X, t, x0, t0, sx, sy):
    return np.exp(-0.5 * (((X - x0) / sx) ** 2 + ((t - t0) / sy) ** 2))


def _sym(X, t, x0, t0, sx, sy):
    """A pair of Gaussians mirrored about the midline (exactly symmetric)."""
    return _g2(X, t, x0, t0, sx, sy) + _g2(X, t, -x0, t0, sx, sy)


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _softplus(x, w):
    return w * np.logaddexp(0.0, x / w)


# ---------------------------------------------------------------------------------------
# the mean face: cylindrical relief r(s, t)
# ---------------------------------------------------------------------------------------

# base head radius along three meridians (front, 45 degrees, side) as functions of t
_R_FRONT = _Profile([(-100, 50), (-92, 55), (-84, 59.5), (-76, 62.5), (-68, 64.5), (-60, 65.8),
                    (-52, 66.5), (-40, 67.5), (-25, 68), (-10, 67), (5, 66), (20, 66), (35, 66),
                    (50, 65.5), (65, 64.5), (80, 61), (95, 56), (108, 50), (120, 44)])
_R_45 = _Profile([(-100, 44), (-92, 46), (-84, 48.5), (-76, 51), (-68, 54), (-60, 57), (-52, 60),
                 (-40, 63), (-25, 66), (-10, 68), (5, 68.5), (20, 67.5), (35, 67),
                 (50, 68), (65, 66), (80, 62), (95, 58), (108, 53), (120, 49)])
_R_SIDE = _Profile([(-100, 44), (-92, 46), (-84, 48), (-76, 50), (-68, 52), (-60, 54.5), (-52, 57),
                   (-40, 61), (-25, 66), (-10, 70), (5, 72), (20, 73), (35, 73),
                   (50, 73), (65, 72), (80, 70), (95, 66), (108, 62), (120, 58)])
# lower border of the mandible (t) as a function of |s| in degrees, and the neck below it
_JAW_LINE = _Profile([(0, -82.0), (20, -80.0), (40, -73.5), (60, -64.0), (72, -56.0), (80, -47.0),
                     (88, -34.0), (96, -18.0), (106, 0.0), (115, 14.0)])
_NECK_R = 56.0                  # neck radius (mm) ...
_NECK_Z = -31.0                 # ... about a vertical axis this far behind the origin

# nose ridge height above the base and its half-width along the midline
_NOSE_H = _Profile([(60, 0), (48, 0), (42, 0.3), (37, 1.2), (32, 3.4), (26, 6.8), (20, 10.3), (14, 13.6),
                   (8, 16.6), (4, 18.0), (1, 18.3), (-2, 17.4), (-5, 15.0), (-8, 10.8), (-11, 5.5),
                   (-14, 1.8), (-17, 0.4), (-21, 0), (-30, 0)])
_NOSE_W = _Profile([(60, 9), (40, 8), (32, 6.5), (22, 6.8), (12, 8.0), (4, 9.0), (-4, 9.5),
                   (-10, 8.5), (-20, 8)])

# mouth: stomion line, lens half-height, vermilion borders (functions of the
# normalised mouth coordinate u = s / _MOUTH_S, |u| <= 1 between the inner corners)
_MOUTH_S = 20.4 * _DEG          # inner mouth corner (landmarks 60 / 64)
_MOUTH_T = -33.4                # stomion at the midline
_LENS_H = 0.8                   # lens half-height at the midline (mm)
_CORNER_S = 22.9 * _DEG         # outer mouth corner (landmarks 48 / 54)


def _mouth_line(s):
    u = s / _MOUTH_S
    return _MOUTH_T - 1.5 * u ** 2


def _lens_half(s):
    u = np.clip(np.abs(s) / _MOUTH_S, 0.0, 1.0)
    return _LENS_H * np.sqrt(1.0 - u ** 2)


def _upper_border(s):
    """Upper vermilion border (t) with a Cupid's bow; meets the mouth line at the corners."""
    u = s / _CORNER_S
    return (_mouth_line(s) + 9.2 * (1.0 - u ** 2) + 0.6 * _g(u, 0.24, 0.09) + 0.6 * _g(u, -0.24, 0.09)
            - 0.9 * _g(u, 0.0, 0.07))


def _lower_border(s):
    """Lower vermilion border (t); meets the mouth line at the corners."""
    u = s / _CORNER_S
    return _mouth_line(s) - 10.4 * (1.0 - u ** 2)


# eyes: inner / outer corner of the left eye (s in radians, t in mm); right is mirrored
_EYE_IN = (17.8 * _DEG, 32.5)
_EYE_OUT = (44.8 * _DEG, 34.3)
_EYE_R = 61.0                   # radius used to turn eye angles into mm


def _lids(u):
    """Upper and lower lid heights (mm) above the corner-to-corner line at along-eye
    coordinate ``u`` (0 inner corner, 1 outer corner)."""
    uc = np.clip(u, 0.0, 1.0)
    return 7.9 * np.sin(np.pi * uc ** 0.85) ** 0.8, -3.3 * np.sin(np.pi * uc ** 1.1) ** 0.9


def _eye_frame(s, t):
    """Per point (either eye, by ``|s|``): along-eye coordinate ``u``, height ``h`` (mm)
    above the corner-to-corner line, and the lid heights ``up``, ``lo`` at ``u``."""
    u = (np.abs(s) - _EYE_IN[0]) / (_EYE_OUT[0] - _EYE_IN[0])
    h = t - (_EYE_IN[1] + (_EYE_OUT[1] - _EYE_IN[1]) * u)
    up, lo = _lids(u)
    return u, h, up, lo


# centre of the iris (left eye; s in radians, t in mm)
_IRIS_S = float(_EYE_IN[0] + 0.5 * (_EYE_OUT[0] - _EYE_IN[0]))
_IRIS_T = float(0.5 * (_EYE_IN[1] + _EYE_OUT[1]) + 1.3)


def _brow_curve(sa):
    """Height (t) of the eyebrow centre line as a function of |s| (radians)."""
    d = sa / _DEG
    return 56.5 + 5.5 * np.sin(np.clip((d - 6.0) / 56.0, 0.0, 1.0) * np.pi) ** 1.2 - 6e-4 * d ** 2


def _relief(s, t, a):
    """Radius of the surface at (s, t) before the tangential displacement fields.

    ``a`` is the padded identity vector (shape coefficients first).
    """
    X = s * _R_ARC
    c2, c4 = np.cos(2 * s), np.cos(4 * s)
    rf, r45, rs = _R_FRONT(t), _R_45(t), _R_SIDE(t)
    a0 = (rf + 2 * r45 + rs) / 4
    a1 = (rf - rs) / 2
    a2 = (rf - 2 * r45 + rs) / 4
    r = a0 + a1 * c2 + a2 * c4

    # forehead slope (identity)
    r = r - 0.07 * a[14] * _softplus(t - 45.0, 8.0)

    # ---- nose
    nose = _NOSE_H(t) * np.exp(-0.5 * (X / _NOSE_W(t)) ** 2)
    nose += 3.2 * _g2(X, t, 0.0, 1.0, 6.5, 5.0)                     # tip lobule
    nose += 1.2 * (_g2(X, t, 3.5, 2.5, 3.0, 3.5) + _g2(X, t, -3.5, 2.5, 3.0, 3.5))   # domes
    alae = 6.5 * _sym(X, t, 13.0, -5.0, 4.6, 4.2)                   # alar wings
    alae -= 1.6 * _sym(X, t, 17.0, -3.0, 1.6, 5.0)                  # alar crease
    nose -= 2.0 * _sym(X, t, 6.5, -9.5, 3.2, 1.6)                   # nostril recess
    r += (1.0 + 0.18 * a[3]) * (nose + alae)

    # ---- forehead, brows, eyes
    sa = np.abs(s)
    brow_t = _brow_curve(sa)
    brow = 2.3 * _g(t, brow_t - 4.5, 7.0) * _smoothstep((72 * _DEG - sa) / (28 * _DEG))
    brow += 1.2 * _g2(X, t, 0.0, 48.0, 11.0, 6.5)                   # glabella
    brow -= 1.4 * _g2(X, t, 0.0, 39.0, 7.0, 3.5)                    # nasion
    r += (1.0 + 0.3 * a[12]) * brow

    socket = -8.0 * _sym(X, t, 29.0 * _DEG * _R_ARC, 34.0, 11.5, 8.0)
    socket -= 3.0 * _sym(X, t, 19.0 * _DEG * _R_ARC, 34.0, 4.5, 5.0)   # inner canthus depth
    r += socket
    u, h, up, lo = _eye_frame(s, t)
    ex = sa * _EYE_R - _IRIS_S * _EYE_R
    ey = t - _IRIS_T
    r += 6.0 * np.exp(-1.6 * ((ex / 13.0) ** 2 + (ey / 11.0) ** 2))   # eyeball under the lids
    r += 0.7 * np.exp(-0.5 * (ex ** 2 + ey ** 2) / 4.5 ** 2)         # cornea
    inside_u = _smoothstep(u / 0.05) * _smoothstep((1.0 - u) / 0.05)
    m_up = _smoothstep((up - h) / 0.6 + 0.5)
    m_lo = _smoothstep((h - lo) / 0.6 + 0.5)
    r -= 1.2 * inside_u * m_up * m_lo                                 # lid margins
    env = np.sin(np.pi * np.clip(u, 0, 1)) ** 2
    r += 0.7 * _g(h, up + 1.2, 1.1) * env * (1 - m_up * inside_u)     # upper tarsal fold
    r -= 1.2 * _g(h, up + 4.8, 1.6) * env                            # upper lid crease
    r += 0.5 * _g(h, lo - 1.5, 1.6) * env                            # lower lid
    r -= 0.5 * _g(h, lo - 5.0, 2.2) * env                            # lower lid groove

    # ---- cheeks
    r += (4.0 + 2.5 * a[13]) * _sym(X, t, 45 * _DEG * _R_ARC, 12.0, 15.0, 11.0)
    r -= 1.4 * _sym(X, t, 27 * _DEG * _R_ARC, 21.0, 10.0, 4.0)     # under-eye hollow
    r -= 2.5 * _sym(X, t, 73 * _DEG * _R_ARC, 46.0, 12.0, 16.0)    # temples
    # nasolabial fold: a soft groove from beside the ala to outside the mouth corner
    for sgn in (1.0, -1.0):
        p0 = np.array([sgn * 18.0, -5.0])
        p1 = np.array([sgn * 31.0, -43.0])
        d = p1 - p0
        q = np.stack([X - p0[0], t - p0[1]], -1) @ d / (d @ d)
        qc = np.clip(q, 0.0, 1.0)
        dx, dy = X - (p0[0] + qc * d[0]), t - (p0[1] + qc * d[1])
        dist = np.hypot(dx, dy)
        fade = np.sin(np.pi * qc) ** 2
        r -= 0.9 * np.exp(-0.5 * (dist / 3.0) ** 2) * fade
        r += 1.1 * np.exp(-0.5 * (dist / 9.0) ** 2) * fade * _smoothstep((dx * sgn) / 12.0 + 0.5)

    # ---- mouth
    lip_a = 1.0 + 0.25 * a[8]
    r += 5.0 * _g2(X, t, 0.0, -29.0, 21.0, 12.0)                     # dental arch
    sc = np.clip(s, -_CORNER_S, _CORNER_S)
    tm = _mouth_line(sc)
    tu = _upper_border(sc)
    tl = _lower_border(sc)
    u_m = sa / _CORNER_S
    taper = np.exp(-0.5 * (np.maximum(u_m - 0.72, 0) / 0.17) ** 2)
    up_rel = (t - tm) / np.hypot(tu - tm, 1.5)
    lo_rel = (tm - t) / np.hypot(tm - tl, 1.5)
    upper = np.exp(-0.5 * ((up_rel - 0.5) / 0.33) ** 2)
    lower = np.exp(-0.5 * ((lo_rel - 0.52) / 0.36) ** 2)
    r += lip_a * (2.8 * upper + 4.2 * lower) * taper
    r += 0.6 * lip_a * _g(t, tu + 0.3, 0.7) * taper                  # vermilion ridge
    # mouth line crease, fading a few mm beyond the inner corners
    r -= 2.2 * _g(t, _mouth_line(s), 1.1) * np.exp(-0.5 * (np.maximum(sa - _MOUTH_S, 0) / (3.0 / _R_ARC)) ** 2)
    # philtrum: two columns from the nostril sills to the peaks of the Cupid's bow
    win = _smoothstep((-12.0 - t) / 5.0) * _smoothstep((t - tu - 0.3) / 3.0)
    r += win * (0.45 * _sym(X, t, 4.4, -19.0, 1.8, 30.0) - 0.35 * _g(X, 0.0, 2.0))
    r -= 2.2 * _g2(X, t, 0.0, -51.0, 16.0, 3.2)                      # labiomental fold
    r += (3.5 + 3.0 * a[11]) * _g2(X, t, 0.0, -64.0, 13.0, 7.5)      # chin
    r += 2.5 * a[15] * _g2(X, t, 0.0, -12.0, 26.0, 20.0)             # midface
    r += 1.0 * _sym(X, t, 72 * _DEG * _R_ARC, 14.0, 14.0, 9.0)       # zygomatic arch
    r -= 1.8 * _sym(X, t, 55 * _DEG * _R_ARC, -18.0, 13.0, 12.0)     # sub-malar hollow

    # ---- below the mandible the surface turns under the jaw towards the neck
    q = _JAW_LINE(sa / _DEG) + 2.5 - t                 # mm of t below the jaw line
    w = _under_jaw(q) / (_UNDER_JAW_T - _UNDER_JAW_EDGE)
    cs, sn = np.cos(s), np.sin(s)
    r_neck = _NECK_Z * cs + np.sqrt(_NECK_R ** 2 - (_NECK_Z * sn) ** 2)
    return r + w * (r_neck - r)


_UNDER_JAW_T = 20.0     # t-extent (mm) of the band in which the surface turns under the jaw
_UNDER_JAW_DY = 0.3     # dy/dt inside the band: the underside of the jaw is nearly horizontal
_UNDER_JAW_EDGE = 5.0   # mm of t over which the surface turns round the jaw's edge


def _int_smoothstep(x):
    """The integral of :func:`_smoothstep` from -inf to ``x``."""
    xc = np.clip(x, 0.0, 1.0)
    return np.where(x > 1.0, x - 0.5, xc ** 3 - 0.5 * xc ** 4)


def _under_jaw(q):
    """Integral over ``q`` of a smooth box that rises over (0, c) mm below the jaw line,
    is 1 down to ``T - c`` and falls to 0 at ``T`` (``T = _UNDER_JAW_T``, ``c =
    _UNDER_JAW_EDGE``): 0 above the line, ``T - c`` far below."""
    c = _UNDER_JAW_EDGE
    return c * (_int_smoothstep(q / c) - _int_smoothstep((q - _UNDER_JAW_T + c) / c))


_JAW_OPEN_DEG = 18.0                  # jaw rotation at jaw_open = 1
_HINGE = np.array([0.0, 8.0, -8.0])   # the jaw turns about the x axis through (y, z) = (8, -8)
_JAW_GLIDE = (-2.0, 12.0)             # ... and glides (dy, dz) mm forward at jaw_open = 1


def _jaw_weight(s, t):
    """0 for points carried by the skull, 1 for points carried by the mandible.

    Across the lips the weight steps from ``w_top`` (upper inner lip line) to ``w_bot``
    (lower inner lip line): 0 -> 1 at the midline, closing to 0.45 -> 0.45 at the
    mouth corners, so an open mouth is oval. Above the upper lip it decays to 0 over
    ``H_up`` mm, below the lower lip it reaches 1 within ``H_dn`` mm; beyond the corners
    the dividing line rises towards the ear lobe (30 mm up, 70 mm out) and both
    transitions widen (to about 30 mm), so nothing above the cheekbones moves.
    """
    sa = np.abs(s)
    u = np.minimum(sa / _MOUTH_S, 1.0)
    out = np.maximum(sa - _MOUTH_S, 0.0) * _R_ARC           # mm beyond the inner corner
    g = _lens_half(s)
    centre = _mouth_line(np.minimum(sa, _MOUTH_S)) + 30.0 * _smoothstep(out / 70.0)
    t_up, t_lo = centre + g, centre - g
    w_top = 0.45 * u ** 4
    w_bot = w_top + (1.0 - w_top) * (1.0 - u ** 2) ** 1.3
    widen = 0.25 * 60.0 * _smoothstep(out / 60.0)
    h_up = 6.0 + 10.0 * u ** 2 + widen
    h_dn = 2.0 + 14.0 * u ** 2 + widen
    above = w_top * _smoothstep(1.0 - (t - t_up) / h_up)
    lens = w_top + (w_bot - w_top) * _smoothstep((t_up - t) / np.maximum(t_up - t_lo, 1e-9))
    below = w_bot + (1.0 - w_bot) * _smoothstep((t_lo - t) / h_dn)
    return np.where(t >= t_up, above, np.where(t <= t_lo, below, lens))


def _displacements(s, t, a, e):
    """Tangential (mm along +s), vertical (mm) and radial (mm) displacement fields."""
    X = s * _R_ARC
    sa = np.abs(s)
    ds = np.zeros_like(s)
    dt = np.zeros_like(s)
    dr = np.zeros_like(s)

    # ---- identity
    w_nose = _g2(X, t, 0.0, -1.0, 16.0, 14.0)
    ds += 0.16 * a[4] * X * w_nose                                    # nose width
    dt -= 2.6 * a[5] * _g2(X, t, 0.0, -2.0, 14.0, 11.0)               # nose length (tip drops)
    ex = _IRIS_S * _R_ARC
    w_left, w_right = _g2(X, t, ex, 34.0, 15.0, 12.0), _g2(X, t, -ex, 34.0, 15.0, 12.0)
    ds += 2.2 * a[6] * (w_left - w_right)                             # eye spacing
    ds += 0.09 * a[7] * ((X - ex) * w_left + (X + ex) * w_right)      # eye size
    dt += 0.09 * a[7] * (t - 34.0) * (w_left + w_right)
    tm = _mouth_line(s)
    w_lip = _g2(X, t, 0.0, _MOUTH_T, 24.0, 9.0)
    dt += 0.10 * a[8] * (t - tm) * w_lip                              # lip height
    ds += 0.08 * a[9] * X * _g2(X, t, 0.0, _MOUTH_T, 30.0, 11.0)      # mouth width
    dt -= 1.5 * a[11] * _g2(X, t, 0.0, -66.0, 16.0, 11.0)             # chin height
    w_brow = _g(t, 55.0, 7.0) * _smoothstep((75 * _DEG - sa) / (25 * _DEG))
    dt += 1.6 * a[12] * w_brow                                        # brow height
    # asymmetry: one side slightly higher, nose bent
    dt += 1.2 * a[16] * (X / 60.0) * _g2(X, t, 0.0, 10.0, 60.0, 60.0)
    ds += 1.0 * a[16] * _g2(X, t, 0.0, 5.0, 12.0, 18.0)

    # ---- expression
    if e[1] != 0.0:   # smile: corners up, out and back; cheeks up
        xc = _CORNER_S * _R_ARC
        w_l, w_r = _g2(X, t, xc, _MOUTH_T - 1.5, 9.0, 8.0), _g2(X, t, -xc, _MOUTH_T - 1.5, 9.0, 8.0)
        w_c = w_l + w_r
        ds += e[1] * 4.0 * (w_l - w_r)
        dt += e[1] * 4.5 * w_c
        dr -= e[1] * 2.5 * w_c
        w_k = _sym(X, t, 36 * _DEG * _R_ARC, -8.0, 13.0, 12.0)
        dt += e[1] * 2.2 * w_k
        dr += e[1] * 1.8 * w_k
        dt += e[1] * 1.0 * _g2(X, t, 0.0, -26.0, 18.0, 5.0)           # upper lip lifts
    if e[2] != 0.0:   # brow raise
        w_b = _g(t, 60.0, 14.0) * _smoothstep((80 * _DEG - sa) / (30 * _DEG))
        w_b *= _smoothstep((t - 37.0) / 15.0)
        dt += e[2] * 8.0 * w_b
        dr -= e[2] * 0.45 * _g(t, 75.0, 12.0) * np.cos(2 * np.pi * (t - 70.0) / 9.0) \
            * _smoothstep((60 * _DEG - sa) / (25 * _DEG))             # forehead wrinkles
    if e[3] != 0.0:   # pucker: lips forward and together
        w_p = _g2(X, t, 0.0, _MOUTH_T, 17.0, 9.0)
        dr += e[3] * 6.0 * w_p
        ds -= e[3] * 0.35 * X * w_p
    if e[0] != 0.0:   # mouth cavity: the membrane between the lips sinks as the jaw opens
        g = _lens_half(s)
        f = np.clip((t - _mouth_line(np.minimum(sa, _MOUTH_S)) + g) / np.maximum(2 * g, 1e-9), 0.0, 1.0)
        dr -= e[0] * 12.0 * 4.0 * f * (1.0 - f) * (sa < _MOUTH_S) * (1.0 - (sa / _MOUTH_S) ** 2)
    return ds, dt, dr


def _pad(vec, n, name):
    if vec is None:
        return np.zeros(n)
    v = np.asarray(vec, dtype=np.float64).reshape(-1)
    if v.size > n:
        raise ValueError(f"{name} has {v.size} components but at most {n} are defined")
    if not np.isfinite(v).all():
        raise ValueError(f"{name} contains NaN/inf")
    out = np.zeros(n)
    out[:v.size] = v
    return out


def _check_st(st, name="st"):
    st = np.asarray(st, dtype=np.float64)
    if st.ndim != 2 or st.shape[1] != 2:
        raise ValueError(f"{name} must have shape (k, 2), got {st.shape}")
    if not np.isfinite(st).all():
        raise ValueError(f"{name} contains NaN/inf")
    return st


def _evaluate(s, t, a, e):
    r = _relief(s, t, a)
    ds, dt, dr = _displacements(s, t, a, e)
    sp = s + ds / np.maximum(r, 1.0)
    # under the jaw t runs on while y hardly changes (so t stays close to arc length)
    q = _JAW_LINE(np.abs(s) / _DEG) + 2.5 - t
    tp = t + dt + (1.0 - _UNDER_JAW_DY) * _under_jaw(q)
    rp = r + dr
    x = rp * np.sin(sp)
    y = tp.copy()
    z = rp * np.cos(sp)
    # global identity warps
    x = x * (1.0 + 0.035 * a[0])
    x = x * (1.0 + 0.07 * a[10] * _smoothstep((-22.0 - y) / 35.0) * _smoothstep(np.abs(sp) / (35 * _DEG)))
    y = y - 0.035 * a[1] * _softplus(25.0 - y, 6.0)
    z = z + 0.045 * a[2] * (z - 20.0)
    P = np.stack([x, y, z], axis=-1)
    theta = _JAW_OPEN_DEG * _DEG * e[0]
    if theta != 0.0:
        # the mandible turns about the hinge (chin down and back) while the condyles
        # glide forward; the skin under the jaw stretches to the (fixed) neck
        w = _jaw_weight(s, t) * (1.0 - _under_jaw(q) / (_UNDER_JAW_T - _UNDER_JAW_EDGE))
        c, si = np.cos(theta), np.sin(theta)
        rel_y = P[:, 1] - _HINGE[1]
        rel_z = P[:, 2] - _HINGE[2]
        ny = c * rel_y - si * rel_z + _HINGE[1] + _JAW_GLIDE[0] * e[0]
        nz = si * rel_y + c * rel_z + _HINGE[2] + _JAW_GLIDE[1] * e[0]
        P[:, 1] += w * (ny - P[:, 1])
        P[:, 2] += w * (nz - P[:, 2])
    return P


def evaluate(st: np.ndarray, *, identity=None, expression=None) -> np.ndarray:
    """Surface point at canonical coordinates (the ground-truth correspondence).

    Parameters
    ----------
    st : (k, 2) float64
        Canonical coordinates ``(s, t)``: ``s`` angle in radians (+ = subject's left,
        +x), ``t`` height in mm. Points outside :func:`in_domain` are still evaluated
        (the map is smooth everywhere) but only the domain is meant to be a face.
    identity : (<= N_IDENTITY,) float64, optional
        Identity coefficients (~ N(0, 1)); shorter vectors are zero-padded, None = mean.
    expression : (<= N_EXPRESSION,) float64, optional
        Expression weights in [0, 1] (see :data:`EXPRESSION_NAMES`); None = neutral.

    Returns
    -------
    (k, 3) float64
        Points in the canonical frame (mm, y up, +z towards the viewer).
    """
    st = _check_st(st)
    a = _pad(identity, N_IDENTITY, "identity")
    e = _pad(expression, N_EXPRESSION, "expression")
    return _evaluate(st[:, 0], st[:, 1], a, e)


def surface_normals(st: np.ndarray, *, identity=None, expression=None, step: float = 1e-3) -> np.ndarray:
    """Outward unit normals of the analytic surface at ``st`` (central differences).

    Parameters
    ----------
    st : (k, 2) float64
    identity, expression : see :func:`evaluate`
    step : float
        Difference step in mm (``s`` steps are ``step / 66`` radians).

    Returns
    -------
    (k, 3) float64
    """
    st = _check_st(st)
    hs = step / _R_ARC
    ev = lambda q: evaluate(q, identity=identity, expression=expression)  # noqa: E731
    dps = ev(st + [hs, 0]) - ev(st - [hs, 0])
    dpt = ev(st + [0, step]) - ev(st - [0, step])
    n = np.cross(dps, dpt)
    return n / np.linalg.norm(n, axis=1, keepdims=True)


# ---------------------------------------------------------------------------------------
# landmarks: canonical coordinates of the 68 iBUG points
# ---------------------------------------------------------------------------------------

_NOSE_TIP_T = 1.2546        # t of the most forward point of the mean face (the nose tip)


def _lid_point(u, upper, side):
    """st of the point on the upper / lower lid at along-eye coordinate u of eye ``side``."""
    s = _EYE_IN[0] + (_EYE_OUT[0] - _EYE_IN[0]) * u
    up, lo = _lids(u)
    t = _EYE_IN[1] + (_EYE_OUT[1] - _EYE_IN[1]) * u + (up if upper else lo)
    return (side * s, float(t))


def _landmark_st():
    D = _DEG
    right = {}
    # jaw contour, right half (0..7) and the chin point (8)
    jaw = [(92.0, 34.0), (91.0, 14.0), (88.0, -6.0), (82.5, -27.0), (73.5, -49.5)]
    for i, (sd, t) in enumerate(jaw):
        right[i] = (-sd * D, t)
    for i, sd in zip((5, 6, 7), (55.0, 36.0, 18.0)):
        right[i] = (-sd * D, float(_JAW_LINE(sd)) + 3.5)
    right[8] = (0.0, float(_JAW_LINE(0.0)) + 3.5)
    # right brow, outer (17) to inner (21), on the eyebrow centre line
    for i, sd in zip(range(17, 22), (56.0, 45.0, 34.0, 23.0, 12.0)):
        right[i] = (-sd * D, float(_brow_curve(sd * D)))
    # nose bridge and tip
    right[27] = (0.0, 38.0)
    right[28] = (0.0, 27.0)
    right[29] = (0.0, 16.0)
    right[30] = (0.0, _NOSE_TIP_T)
    # nose base
    right[31] = (-10.2 * D, -10.4)
    right[32] = (-5.0 * D, -12.0)
    right[33] = (0.0, -13.0)
    # right eye: 36 outer corner, 37/38 upper lid, 39 inner corner, 40/41 lower lid
    right[36] = (-_EYE_OUT[0], _EYE_OUT[1])
    right[37] = _lid_point(2 / 3, True, -1.0)
    right[38] = _lid_point(1 / 3, True, -1.0)
    right[39] = (-_EYE_IN[0], _EYE_IN[1])
    right[40] = _lid_point(1 / 3, False, -1.0)
    right[41] = _lid_point(2 / 3, False, -1.0)
    # outer lip: 48 right corner, 49..51 upper border to the midline; 57..59 lower border
    right[48] = (-_CORNER_S, float(_mouth_line(_CORNER_S)))
    for i, u in zip((49, 50, 51), (0.62, 0.24, 0.0)):
        right[i] = (-u * _CORNER_S, float(_upper_border(u * _CORNER_S)))
    for i, u in zip((59, 58, 57), (0.62, 0.3, 0.0)):
        right[i] = (-u * _CORNER_S, float(_lower_border(u * _CORNER_S)))
    # inner lip: 60 right inner corner, 61/62 upper, 66/67 lower
    right[60] = (-_MOUTH_S, float(_mouth_line(_MOUTH_S)))
    for i, u, sgn in ((61, 0.45, 1.0), (62, 0.0, 1.0), (67, 0.45, -1.0), (66, 0.0, -1.0)):
        s = u * _MOUTH_S
        right[i] = (-s, float(_mouth_line(s) + sgn * _lens_half(s)))
    out = np.zeros((68, 2))
    for i, (s, t) in right.items():
        out[i] = (s, t)
        j = int(MIRROR_68[i])
        out[j] = (-s, t)
    for i in range(68):   # midline points: exactly s = 0
        if MIRROR_68[i] == i:
            out[i, 0] = 0.0
    return out


LANDMARK_ST = _landmark_st()
LANDMARK_ST.setflags(write=False)
#: ``LANDMARK_ST`` is (68, 2) float64: canonical coordinates of the 68 iBUG landmarks.


# ---------------------------------------------------------------------------------------
# procedural texture
# ---------------------------------------------------------------------------------------

_X_BOX = (-S_LIMIT * _R_ARC - 10.0, S_LIMIT * _R_ARC + 10.0)
_T_BOX = (T_RANGE[0] - 10.0, T_RANGE[1] + 10.0)


class _Noise:
    """Smooth value noise on the (X, t) plane (mm): unit-variance Gaussian lattice values
    at spacing ``cell = (along X, along t)`` mm, interpolated bicubically."""

    def __init__(self, rng, cell):
        cx, cy = (cell, cell) if np.isscalar(cell) else cell
        self.cx, self.cy = float(cx), float(cy)
        nx = int(np.ceil((_X_BOX[1] - _X_BOX[0]) / cx)) + 4
        ny = int(np.ceil((_T_BOX[1] - _T_BOX[0]) / cy)) + 4
        g = rng.standard_normal((ny, nx)).astype(np.float32)
        self.grid = g / 0.65   # bicubic interpolation of white noise has std ~0.65

    def __call__(self, X, t):
        gx = (X - _X_BOX[0]) / self.cx + 1.0
        gy = (t - _T_BOX[0]) / self.cy + 1.0
        k = gx.size
        w = 4096
        rows = -(-k // w)
        pad = rows * w - k
        mx = np.pad(gx.astype(np.float32), (0, pad)).reshape(rows, w)
        my = np.pad(gy.astype(np.float32), (0, pad)).reshape(rows, w)
        out = cv2.remap(self.grid, mx, my, interpolation=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT_101)
        return out.reshape(-1)[:k].astype(np.float64)


_SPOT_CELL = 3.0   # mm; spots reach at most ~1.5 x 2.2 mm


class _TextureDetail:
    """Everything random about a face's skin: noise fields and the freckles / moles."""

    def __init__(self, seed):
        rng = np.random.default_rng(seed)
        self.n_large = _Noise(rng, 14.0)
        self.n_mid = _Noise(rng, 4.0)
        self.n_small = _Noise(rng, 1.3)
        self.n_pore = _Noise(rng, 0.55)
        self.n_brow = _Noise(rng, (0.28, 2.2))     # hair strands, roughly vertical
        self.n_hair = _Noise(rng, (0.35, 3.5))
        # freckles (small, faint) and a few moles (larger, darker), placed on the face
        n_fr, n_mole = 160, 6
        k = n_fr + n_mole
        cx = rng.uniform(-80, 80, k * 3) * _DEG * _R_ARC
        ct = rng.uniform(-80, 95, k * 3)
        keep = ~_near_eye_or_mouth(cx / _R_ARC, ct)
        cx, ct = cx[keep][:k], ct[keep][:k]
        self.spot_xy = np.stack([cx, ct], 1)
        rad = np.exp(rng.uniform(np.log(0.35), np.log(1.1), cx.size))
        dark = rng.uniform(0.12, 0.35, cx.size)
        rad[-n_mole:] = rng.uniform(1.2, 2.2, n_mole)
        dark[-n_mole:] = rng.uniform(0.45, 0.65, n_mole)
        self.spot_r = rad
        self.spot_dark = dark
        self.tree = cKDTree(self.spot_xy)
        # coarse occupancy grid: cells within reach of some spot
        nx = int(np.ceil((_X_BOX[1] - _X_BOX[0]) / _SPOT_CELL)) + 1
        ny = int(np.ceil((_T_BOX[1] - _T_BOX[0]) / _SPOT_CELL)) + 1
        occ = np.zeros((ny, nx), dtype=bool)
        gx = ((cx - _X_BOX[0]) / _SPOT_CELL).astype(int)
        gy = ((ct - _T_BOX[0]) / _SPOT_CELL).astype(int)
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                occ[np.clip(gy + dy, 0, ny - 1), np.clip(gx + dx, 0, nx - 1)] = True
        self.spot_cells = occ


def _near_eye_or_mouth(s, t):
    u, h, up, lo = _eye_frame(s, t)
    eye = (u > -0.15) & (u < 1.15) & (h > lo - 3) & (h < up + 3)
    mouth = (np.abs(s) < _CORNER_S * 1.1) & (t > _lower_border(np.clip(s, -_CORNER_S, _CORNER_S)) - 2) \
        & (t < _upper_border(np.clip(s, -_CORNER_S, _CORNER_S)) + 2)
    return eye | mouth


_DETAIL_CACHE: dict = {}


def _detail(seed):
    d = _DETAIL_CACHE.get(seed)
    if d is None:
        if len(_DETAIL_CACHE) > 8:
            _DETAIL_CACHE.clear()
        d = _DETAIL_CACHE[seed] = _TextureDetail(seed)
    return d


def _identity_texture_seed(a):
    digest = hashlib.blake2b(np.round(a, 9).astype("<f8").tobytes(), digest_size=8).digest()
    return int.from_bytes(digest, "little")


_HAIRLINE = _Profile([(0, 101.0), (20, 100.0), (38, 96.0), (52, 91.0), (64, 86.0), (72, 76.0),
                     (79, 58.0), (85, 36.0), (90, 20.0), (96, 10.0), (104, 6.0), (115, 6.0)])


def _blend(col, idx, target, w):
    """In place: ``col[idx] += w * (target - col[idx])`` (target (3,) or (len(idx), 3))."""
    c = col[idx]
    c += (np.asarray(target, dtype=np.float32) - c) * np.asarray(w, dtype=np.float32)[:, None]
    col[idx] = c


def _sigmoid(x):
    return 1.0 / (1.0 + np.exp(-x))


def texture_color(st: np.ndarray, *, identity=None, texture_seed: int | None = None) -> np.ndarray:
    """Albedo of the synthetic face at canonical coordinates (the ground-truth texture).

    Skin (tone from the identity's appearance components) with mottling, pores, freckles
    and a few moles, cheek and nose redness, eyebrows, eyes (sclera, iris, pupil, lashes,
    caruncle), lips with a dark mouth line, nostrils and a hairline with sideburns.

    Parameters
    ----------
    st : (k, 2) float64
        Canonical coordinates (see :func:`evaluate`).
    identity : (<= N_IDENTITY,) float64, optional
        Uses components ``skin_tone``, ``skin_redness`` and ``iris_hair_colour``.
    texture_seed : int, optional
        Seed of the random skin detail (noise, freckles, moles). Default: derived from
        ``identity``, so one person always has the same freckles. Pass the same value
        for several faces to give them identical detail.

    Returns
    -------
    (k, 3) float32
        RGB in [0, 1].
    """
    st = _check_st(st)
    a = _pad(identity, N_IDENTITY, "identity")
    seed = _identity_texture_seed(a) if texture_seed is None else int(texture_seed)
    det = _detail(seed)
    s, t = st[:, 0], st[:, 1]
    sa = np.abs(s)
    X = s * _R_ARC

    # ---- skin: tone and redness from the identity, mottling and pores
    tone = float(_sigmoid(1.4 * a[17]))
    light = np.array([0.93, 0.76, 0.65])
    medium = np.array([0.80, 0.58, 0.46])
    dark = np.array([0.46, 0.31, 0.23])
    w_t = 2.0 * tone
    base = light * max(0.0, 1.0 - w_t) + medium * min(w_t, 2.0 - w_t) + dark * max(0.0, w_t - 1.0)
    base = base * np.array([1.0 + 0.04 * a[18], 1.0 - 0.015 * a[18], 1.0 - 0.03 * a[18]])
    pores = det.n_pore(X, t)
    shade = (1.0 + 0.022 * det.n_large(X, t) + 0.018 * det.n_mid(X, t) + 0.022 * det.n_small(X, t)
             - 0.06 * np.maximum(pores - 1.0, 0.0) + 0.01 * pores)
    col = (shade[:, None] * base[None, :]).astype(np.float32)
    # redness of cheeks and nose; a slightly yellower forehead
    blush = 0.55 * _sym(X, t, 40 * _DEG * _R_ARC, 2.0, 16.0, 13.0) + 0.5 * _g2(X, t, 0.0, 0.0, 10.0, 9.0)
    col *= (1.0 - np.clip(blush, 0, 1)[:, None] * np.array([-0.06, 0.16, 0.16])).astype(np.float32)
    fh = _smoothstep((t - 55.0) / 30.0)
    col *= (1.0 - fh[:, None] * np.array([0.03, 0.05, 0.10])).astype(np.float32)
    # freckles and moles (only points in coarse cells near a spot are looked up)
    cx = np.floor((X - _X_BOX[0]) / _SPOT_CELL).astype(np.int64)
    cy = np.floor((t - _T_BOX[0]) / _SPOT_CELL).astype(np.int64)
    ok = (cx >= 0) & (cy >= 0) & (cx < det.spot_cells.shape[1]) & (cy < det.spot_cells.shape[0])
    near = np.flatnonzero(ok)
    near = near[det.spot_cells[cy[near], cx[near]]]
    if near.size:
        d, ii = det.tree.query(np.stack([X[near], t[near]], 1), k=1)
        dark_w = np.exp(-(d / det.spot_r[ii]) ** 4) * det.spot_dark[ii]
        _blend(col, near, col[near] * np.array([0.62, 0.46, 0.36], dtype=np.float32), dark_w)

    # ---- hair colour (eyebrows and scalp)
    hair_w = float(_sigmoid(1.2 * a[19] - 0.8))
    hair = (1 - hair_w) * np.array([0.13, 0.09, 0.07]) + hair_w * np.array([0.52, 0.40, 0.25])
    hair = hair * (0.75 + 0.25 * (1 - tone))

    # ---- eyebrows
    idx = np.flatnonzero((sa > 4 * _DEG) & (sa < 66 * _DEG) & (t > 42) & (t < 70))
    if idx.size:
        si, ti = sa[idx], t[idx]
        brow_c = _brow_curve(si)
        along = np.clip((si / _DEG - 9.0) / 48.0, 0.0, 1.0)
        half = 4.0 - 2.4 * along
        inside = _smoothstep((si / _DEG - 7.0) / 5.0) * _smoothstep((58.0 - si / _DEG) / 6.0)
        m = _smoothstep((half - np.abs(ti - brow_c + 0.8 * (1 - along))) / 2.2 + 0.3) * inside
        dens = np.clip(0.55 + 0.45 * det.n_brow(X[idx], ti), 0.0, 1.0)
        _blend(col, idx, hair, m * (0.3 + 0.65 * dens))

    # ---- scalp hair and sideburns
    th = _HAIRLINE(sa / _DEG)
    idx = np.flatnonzero(t > th - 12.0)
    if idx.size:
        hm = _smoothstep((t[idx] - th[idx] + 2.0 * det.n_large(X[idx], t[idx])
                          + 0.5 * det.n_mid(X[idx], t[idx])) / 5.0 + 0.5)
        hs = np.clip(0.5 + 0.5 * det.n_hair(X[idx], t[idx]), 0, 1)
        hair_col = hair[None, :] * (0.75 + 0.35 * hs)[:, None]
        _blend(col, idx, hair_col, hm)

    # ---- lips and mouth line
    idx = np.flatnonzero((sa < _CORNER_S + 4 / _R_ARC) & (t > _MOUTH_T - 16) & (t < _MOUTH_T + 12))
    if idx.size:
        si, ti = s[idx], t[idx]
        sc = np.clip(si, -_CORNER_S, _CORNER_S)
        tm, tu, tl = _mouth_line(sc), _upper_border(sc), _lower_border(sc)
        lat = _smoothstep((_CORNER_S - np.abs(si)) / (1.2 / _R_ARC) + 0.5)
        lip = _smoothstep((tu - ti) / 0.7 + 0.5) * _smoothstep((ti - tl) / 0.9 + 0.5) * lat
        _blend(col, idx, col[idx] * np.array([0.90, 0.66, 0.66], dtype=np.float32), 0.85 * lip)
        gl = _lens_half(si)
        gap = _g(np.maximum(np.abs(ti - tm) - gl, 0.0), 0.0, 0.7) * _smoothstep(
            (_MOUTH_S + 1.5 / _R_ARC - np.abs(si)) / (1.5 / _R_ARC))
        _blend(col, idx, col[idx] * np.array([0.35, 0.22, 0.22], dtype=np.float32), 0.9 * gap)

    # ---- nostrils
    idx = np.flatnonzero((np.abs(X) < 12) & (t > -15) & (t < -5))
    if idx.size:
        nos = _sym(X[idx], t[idx], 5.8, -9.6, 2.3, 1.1)
        _blend(col, idx, np.array([0.10, 0.05, 0.04]), np.clip(1.4 * nos, 0, 0.95))

    # ---- eyes
    idx = np.flatnonzero((sa > _EYE_IN[0] - 3 * _DEG) & (sa < _EYE_OUT[0] + 3 * _DEG) & (t > 26) & (t < 46))
    if idx.size:
        si, ti = s[idx], t[idx]
        u, h, up, lo = _eye_frame(si, ti)
        inside_u = _smoothstep(u / 0.025) * _smoothstep((1.0 - u) / 0.025)
        open_ = inside_u * _smoothstep((up - h) / 0.35 + 0.5) * _smoothstep((h - lo) / 0.35 + 0.5)
        ex = (np.abs(si) - _IRIS_S) * _EYE_R
        ey = ti - _IRIS_T
        d = np.hypot(ex, ey)
        edge = np.minimum(up - h, h - lo)
        sclera = np.array([0.86, 0.83, 0.79]) * (
            (1.0 - 0.04 * det.n_small(X[idx], ti)) * (0.72 + 0.28 * _smoothstep(edge / 2.0)))[:, None]
        pink = _smoothstep((0.09 - u) / 0.05)[:, None]
        sclera = sclera * (1 - pink) + np.array([0.85, 0.55, 0.52]) * pink
        iris_w = float(_sigmoid(1.3 * a[19]))
        iris_c = (1 - iris_w) * np.array([0.33, 0.19, 0.09]) + iris_w * np.array([0.30, 0.46, 0.58])
        streak = det.n_pore(np.arctan2(ey, ex) * 40.0, d * 0.3)
        iris_b = (0.8 + 0.25 * streak + 0.25 * _smoothstep((d - 2.0) / 3.0)) \
            * (1.0 - 0.6 * _smoothstep((d - 5.1) / 0.8))                       # limbal ring
        w_iris = _smoothstep((5.9 - d) / 0.35 + 0.5)[:, None]
        eye = sclera * (1 - w_iris) + (iris_c[None, :] * iris_b[:, None]) * w_iris
        w_pup = _smoothstep((2.1 - d) / 0.3 + 0.5)[:, None]
        eye = eye * (1 - w_pup) + np.array([0.03, 0.03, 0.035]) * w_pup
        w_hl = _smoothstep((0.6 - np.hypot(ex - 1.3, ey - 1.4)) / 0.3 + 0.5)[:, None]
        eye = eye * (1 - w_hl) + 0.97 * w_hl
        _blend(col, idx, eye, open_)
        # lashes on the upper lid margin, a darker lower lid margin
        env = np.sin(np.pi * np.clip(u, 0, 1)) ** 0.5 * (u > 0) * (u < 1)
        lash = _smoothstep((up + 1.0 - h) / 0.5 + 0.5) * _smoothstep((h - up + 0.2) / 0.4 + 0.5) * env
        _blend(col, idx, np.array([0.07, 0.05, 0.05]), 0.9 * lash)
        low = _smoothstep((h - lo + 0.5) / 0.4 + 0.5) * _smoothstep((lo + 0.1 - h) / 0.4 + 0.5) * env
        _blend(col, idx, col[idx] * np.float32(0.55), low)
    return np.clip(col, 0.0, 1.0, out=col)


# ---------------------------------------------------------------------------------------
# per-scan meshing: a nearly isometric layout, sampled by a rotated, jittered lattice
# ---------------------------------------------------------------------------------------

class _Layout:
    """A 2D layout ``Z = (x, y)`` of the parameter domain that is close to isometric.

    Rows of constant ``t`` are laid out by 3D arc length: ``x = (q - 1/2) L(t)``, ``q``
    the fraction of the row's length to the left of the point and ``L`` the row's
    length (smoothed along ``t`` so that the layout's outline is a smooth curve);
    ``y`` advances by the median spacing of the rows in 3D. A uniform lattice in ``Z``
    is then a nearly uniform, nearly isotropic sampling of the surface, except where a
    row is locally much steeper than its median (the nose's underside, the lip crease,
    the chin's underside, an open mouth), which gets coarser, taller triangles - as a
    scanner would give. Built on an ``(na x nt)`` grid of the domain in ``(a, t)``,
    ``a = s / s_max(t)`` in [-1, 1]; :meth:`to_st` and :meth:`to_layout` are exact
    inverses.
    """

    def __init__(self, a, e, *, na=240, nt=220):
        self.na, self.nt = na, nt
        self.a_nodes = np.linspace(-1.0, 1.0, na + 1)
        self.t_nodes = np.linspace(T_RANGE[0], T_RANGE[1], nt + 1)
        A, T = np.meshgrid(self.a_nodes, self.t_nodes)
        S = A * s_limit(T)
        P = _evaluate(S.ravel(), T.ravel(), a, e).reshape(nt + 1, na + 1, 3)
        seg = np.linalg.norm(P[:, 1:] - P[:, :-1], axis=-1)                     # (nt+1, na)
        C = np.zeros((nt + 1, na + 1))
        C[:, 1:] = np.cumsum(seg, axis=1)
        L = C[:, -1].copy()
        self.C = C / L[:, None]
        rows_per_mm = nt / (T_RANGE[1] - T_RANGE[0])
        self.L = gaussian_filter1d(L, 12.0 * rows_per_mm, mode="nearest")
        p00, p10, p01, p11 = P[:-1, :-1], P[:-1, 1:], P[1:, :-1], P[1:, 1:]
        area = 0.5 * (np.linalg.norm(np.cross(p10 - p00, p11 - p00), axis=-1)
                      + np.linalg.norm(np.cross(p11 - p00, p01 - p00), axis=-1))   # (nt, na)
        gap = np.median(area / (0.5 * (seg[:-1] + seg[1:])), axis=1)              # row spacing
        self.y_nodes = np.concatenate([[0.0], np.cumsum(gap)])
        # area of the layout (mm^2), about the surface's area
        self.area = float(np.sum(0.5 * (self.L[:-1] + self.L[1:]) * np.diff(self.y_nodes)))

    def _row(self, t):
        f = (t - T_RANGE[0]) / (self.t_nodes[1] - self.t_nodes[0])
        j = np.clip(np.floor(f).astype(np.int64), 0, self.nt - 1)
        return j, np.clip(f - j, 0.0, 1.0)

    def half_width(self, y):
        """Half the row length at layout height ``y`` (the outline is ``x = +-half``)."""
        t = np.interp(y, self.y_nodes, self.t_nodes)
        j, w = self._row(t)
        return 0.5 * ((1 - w) * self.L[j] + w * self.L[j + 1])

    def to_st(self, Z):
        """(k, 2) layout points -> (k, 2) canonical ``st``."""
        x, y = Z[:, 0], Z[:, 1]
        t = np.interp(y, self.y_nodes, self.t_nodes)
        j, w = self._row(t)
        Lt = (1 - w) * self.L[j] + w * self.L[j + 1]
        q = np.clip(x / Lt + 0.5, 0.0, 1.0)
        C = self.C

        def cdf(i):
            return (1 - w) * C[j, i] + w * C[j + 1, i]

        lo = np.zeros(x.size, dtype=np.int64)      # invariant: cdf(lo) <= q < cdf(hi)
        hi = np.full(x.size, self.na, dtype=np.int64)
        while np.any(hi - lo > 1):
            mid = (lo + hi) // 2
            le = cdf(mid) <= q
            lo = np.where(le, mid, lo)
            hi = np.where(le, hi, mid)
        c0, c1 = cdf(lo), cdf(lo + 1)
        frac = np.clip((q - c0) / np.maximum(c1 - c0, 1e-300), 0.0, 1.0)
        a = self.a_nodes[lo] + frac * (self.a_nodes[1] - self.a_nodes[0])
        return np.stack([a * s_limit(t), t], axis=1)

    def to_layout(self, st):
        """(k, 2) canonical ``st`` (inside the domain) -> (k, 2) layout points."""
        s, t = st[:, 0], st[:, 1]
        j, w = self._row(t)
        a = np.clip(s / s_limit(t), -1.0, 1.0)
        fa = (a + 1.0) / (self.a_nodes[1] - self.a_nodes[0])
        i = np.clip(np.floor(fa).astype(np.int64), 0, self.na - 1)
        fi = fa - i
        q0 = (1 - fi) * self.C[j, i] + fi * self.C[j, i + 1]
        q1 = (1 - fi) * self.C[j + 1, i] + fi * self.C[j + 1, i + 1]
        q = (1 - w) * q0 + w * q1
        Lt = (1 - w) * self.L[j] + w * self.L[j + 1]
        y = np.interp(t, self.t_nodes, self.y_nodes)
        return np.stack([(q - 0.5) * Lt, y], axis=1)

    def outline(self):
        """Closed outline polygon (m, 2) of the layout, counter-clockwise."""
        y = self.y_nodes
        hw = 0.5 * self.L
        right = np.stack([hw, y], 1)
        left = np.stack([-hw, y], 1)[::-1]
        return np.concatenate([right, left])


def _resample_polyline(P, spacing, *, closed, phase=0.0):
    """Points along a polyline at (about) equal arc-length spacing."""
    Q = np.concatenate([P, P[:1]]) if closed else P
    seg = np.linalg.norm(np.diff(Q, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    total = cum[-1]
    if closed:
        n = max(int(round(total / spacing)), 3)
        d = (phase + np.arange(n)) * (total / n)
    else:
        n = max(int(round(total / spacing)), 1)
        d = np.linspace(0.0, total, n + 1)
    out = np.empty((d.size, 2))
    for c in range(2):
        out[:, c] = np.interp(d, cum, Q[:, c])
    return out


def _lens_curves(n=600):
    """Upper and lower inner-lip lines (st), each (n, 2), from the right to the left corner."""
    s = _MOUTH_S * np.sin(np.linspace(-np.pi / 2, np.pi / 2, n))   # denser at the corners
    tm = _mouth_line(s)
    g = _lens_half(s)
    return np.stack([s, tm + g], 1), np.stack([s, tm - g], 1)


def inner_lip_lines(s: np.ndarray):
    """Heights ``t`` of the upper and lower inner lip lines at ``s`` (the mouth opening,
    whose inside :func:`make_face` removes with ``mouth_hole=True``).

    Parameters
    ----------
    s : (k,) float64
        Angles with ``|s| <=`` the inner mouth corner (``abs(LANDMARK_ST[60, 0])``).

    Returns
    -------
    t_upper, t_lower : (k,) float64
        Equal at the inner mouth corners.
    """
    s = np.asarray(s, dtype=np.float64)
    tm, g = _mouth_line(s), _lens_half(s)
    return tm + g, tm - g


def _in_lens(st):
    s, t = st[:, 0], st[:, 1]
    return (np.abs(s) < _MOUTH_S) & (np.abs(t - _mouth_line(s)) < _lens_half(s))


def _edge_problem(tri, n):
    """None if ``tri`` is an oriented 2-manifold (every directed edge used at most once,
    every undirected edge by at most two triangles), else a description."""
    e = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
    key = np.sort(e[:, 0] * n + e[:, 1])
    if np.any(key[1:] == key[:-1]):
        return "a directed edge is used twice"
    und = np.sort(np.minimum(e[:, 0], e[:, 1]) * n + np.maximum(e[:, 0], e[:, 1]))
    if np.any(und[2:] == und[:-2]):
        return "an edge is shared by more than two triangles"
    return None


def _clean(tri, Zp, stp, layout, h, mouth_hole):
    """Drop triangles outside the outline, inside the mouth or of (near) zero area, and
    orient the rest counter-clockwise in the layout (= outward normals)."""
    d1 = Zp[tri[:, 1]] - Zp[tri[:, 0]]
    d2 = Zp[tri[:, 2]] - Zp[tri[:, 0]]
    cross = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
    cz = Zp[tri].mean(axis=1)
    ok = (np.abs(cross) > 2e-3 * h * h) & (np.abs(cz[:, 0]) < layout.half_width(cz[:, 1]) - 0.02 * h)
    if mouth_hole:
        ok &= ~_in_lens(stp[tri].mean(axis=1))
    tri, cross = tri[ok], cross[ok]
    flip = cross < 0
    tri[flip] = tri[flip][:, [0, 2, 1]]
    return tri


def _triangulate(layout, n_target, rng, *, mouth_hole):
    """Sample the layout with a jittered lattice and triangulate.

    The lattice's own triangles are used away from the outline and the mouth (with the
    jitter bounded, they are exactly the Delaunay triangles there); a Delaunay
    triangulation of a strip of points along those boundaries closes the mesh.

    Returns
    -------
    st : (n, 2) float64
    faces : (m, 3) int64, counter-clockwise in ``st`` (outward normals)
    """
    h = float(np.sqrt(2.0 * layout.area / (np.sqrt(3.0) * n_target)))
    ymax = float(layout.y_nodes[-1])
    hwmax = float(0.5 * layout.L.max())
    # randomly rotated and shifted triangular lattice covering the layout's bounding box
    th = rng.uniform(0.0, np.pi / 3)
    e1 = h * np.array([np.cos(th), np.sin(th)])
    e2 = h * np.array([np.cos(th + np.pi / 3), np.sin(th + np.pi / 3)])
    B = np.stack([e1, e2], 1)
    corners = np.array([[-hwmax, 0.0], [hwmax, 0.0], [hwmax, ymax], [-hwmax, ymax]])
    ij = np.linalg.solve(B, corners.T).T
    lo = np.floor(ij.min(0)).astype(np.int64) - 1
    hi = np.ceil(ij.max(0)).astype(np.int64) + 1
    ni, nj = hi - lo + 1
    I, J = np.meshgrid(np.arange(lo[0], hi[0] + 1), np.arange(lo[1], hi[1] + 1), indexing="ij")
    Zall = np.stack([I.ravel(), J.ravel()], 1) @ B.T + rng.uniform(0.0, 1.0, 2) @ B.T
    inside = (Zall[:, 1] > 0.5 * h) & (Zall[:, 1] < ymax - 0.5 * h)
    inside[inside] = np.abs(Zall[inside, 0]) < layout.half_width(Zall[inside, 1]) - 0.5 * h
    lat = np.flatnonzero(inside)                    # lattice cells that carry a point
    Z = Zall[lat]
    # jitter, bounded by 0.15 h so that no Delaunay edge of the lattice can flip
    r = 0.15 * h * np.sqrt(rng.uniform(0, 1, len(Z)))
    phi = rng.uniform(0, 2 * np.pi, len(Z))
    Z = Z + np.stack([r * np.cos(phi), r * np.sin(phi)], 1)
    st_lat = layout.to_st(Z)

    outline = layout.outline()
    ring = _resample_polyline(outline, h, closed=True, phase=rng.uniform())
    st_ring = layout.to_st(ring)
    dense = [_resample_polyline(outline, 0.2 * h, closed=True)]
    extra_Z, extra_st = [ring], [st_ring]
    keep = np.ones(len(Z), dtype=bool)
    if mouth_hole:
        up, low = _lens_curves()
        up_Z, low_Z = layout.to_layout(up), layout.to_layout(low)
        dense += [up_Z, low_Z]
        keep &= ~_in_lens(st_lat)
        pts_u = _resample_polyline(up_Z, 0.75 * h, closed=False)
        pts_l = _resample_polyline(low_Z, 0.75 * h, closed=False)[1:-1]
        lens_Z = np.concatenate([pts_u, pts_l])
        # put the points exactly on the inner-lip lines (their st), corners shared
        ls = np.clip(layout.to_st(lens_Z)[:, 0], -_MOUTH_S, _MOUTH_S)
        side = np.concatenate([np.ones(len(pts_u)), -np.ones(len(pts_l))])
        lens_st = np.stack([ls, _mouth_line(ls) + side * _lens_half(ls)], 1)
        lens_st[0] = (-_MOUTH_S, _mouth_line(-_MOUTH_S))
        lens_st[len(pts_u) - 1] = (_MOUTH_S, _mouth_line(_MOUTH_S))
        lens_Z = layout.to_layout(lens_st)
        extra_Z.append(lens_Z)
        extra_st.append(lens_st)
    dist = cKDTree(np.concatenate(dense)).query(Z, k=1, distance_upper_bound=3.3 * h)[0]
    keep &= dist > 0.6 * h
    core = keep & (dist > 1.6 * h)
    buffer = core & (dist < 3.2 * h)

    # global point list: kept lattice points, then the ring and lens points
    n_lat = int(keep.sum())
    gid = np.full(len(Z), -1, dtype=np.int64)
    gid[keep] = np.arange(n_lat)
    Zp = np.concatenate([Z[keep]] + extra_Z)
    stp = np.concatenate([st_lat[keep]] + extra_st)
    n_pts = len(Zp)
    is_core = np.zeros(n_pts, dtype=bool)
    is_core[gid[core]] = True

    # lattice triangles among core points
    cell = np.full(ni * nj, -1, dtype=np.int64)
    cell[lat] = np.where(core, gid, -1)
    cell = cell.reshape(ni, nj)
    a_, b_, c_, d_ = cell[:-1, :-1], cell[1:, :-1], cell[:-1, 1:], cell[1:, 1:]
    t1 = np.stack([a_, b_, c_], -1).reshape(-1, 3)
    t2 = np.stack([b_, d_, c_], -1).reshape(-1, 3)
    lat_tri = np.concatenate([t1, t2])
    lat_tri = lat_tri[(lat_tri >= 0).all(1)]

    # Delaunay of the boundary strip (plus a buffer of core points)
    sub = np.concatenate([np.flatnonzero(~is_core), gid[buffer]])
    strip_tri = sub[Delaunay(Zp[sub]).simplices.astype(np.int64)]
    strip_tri = strip_tri[~is_core[strip_tri].all(1)]
    tri = _clean(np.concatenate([lat_tri, strip_tri]), Zp, stp, layout, h, mouth_hole)
    problem = _edge_problem(tri, n_pts)
    if problem is not None:   # not expected with the bounded jitter; be safe anyway
        log.debug("lattice + strip triangulation failed (%s); using a full Delaunay", problem)
        tri = _clean(Delaunay(Zp).simplices.astype(np.int64), Zp, stp, layout, h, mouth_hole)
    used = np.zeros(n_pts, dtype=bool)
    used[tri.ravel()] = True
    remap = np.cumsum(used) - 1
    return stp[used], remap[tri]


# ---------------------------------------------------------------------------------------
# texture atlases
# ---------------------------------------------------------------------------------------

_ST_BOX = np.array([[-S_LIMIT, T_RANGE[0]], [S_LIMIT, T_RANGE[1]]])
_ATLAS_MARGIN = 0.01


def _contiguous_uv(st):
    """uv of the contiguous atlas: an affine image of the st bounding box."""
    lo, hi = _ST_BOX
    return _ATLAS_MARGIN + (1 - 2 * _ATLAS_MARGIN) * (st - lo) / (hi - lo)


def _pixel_uv(size):
    j, i = np.meshgrid(np.arange(size), np.arange(size))
    return np.stack([(j + 0.5) / size, 1.0 - (i + 0.5) / size], -1).reshape(-1, 2)


def _paint_contiguous(size, colour):
    uv = _pixel_uv(size)
    lo, hi = _ST_BOX
    st = lo + (uv - _ATLAS_MARGIN) / (1 - 2 * _ATLAS_MARGIN) * (hi - lo)
    return colour(st).reshape(size, size, 3)


# the 8 symmetries of the unit square, as (swap, flip_a, flip_b) acting on local (a, b)
def _d4(ab, k):
    a, b = ab[:, 0], ab[:, 1]
    if k & 4:
        a, b = b, a
    if k & 1:
        a = 1.0 - a
    if k & 2:
        b = 1.0 - b
    return np.stack([a, b], 1)


def _d4_inv(ab, k):
    a, b = ab[:, 0], ab[:, 1]
    if k & 2:
        b = 1.0 - b
    if k & 1:
        a = 1.0 - a
    if k & 4:
        a, b = b, a
    return np.stack([a, b], 1)


class _ShuffledAtlas:
    """The st box cut into a grid of charts, each placed (with a gutter of its own
    surroundings) into a cell of the atlas under a random permutation, rotation and flip."""

    def __init__(self, rng, st, faces, size):
        nc, nr = [(2, 2), (3, 2), (2, 3), (4, 2)][rng.integers(4)]
        lo, hi = _ST_BOX
        cuts_s = np.linspace(lo[0], hi[0], nc + 1)
        cuts_t = np.linspace(lo[1], hi[1], nr + 1)
        cuts_s[1:-1] += rng.uniform(-0.15, 0.15, nc - 1) * (hi[0] - lo[0]) / nc
        cuts_t[1:-1] += rng.uniform(-0.15, 0.15, nr - 1) * (hi[1] - lo[1]) / nr
        self.cuts_s, self.cuts_t = cuts_s, cuts_t
        self.n = nc * nr
        # each triangle belongs to the chart holding its centroid
        cen = st[faces].mean(axis=1)
        ci = np.clip(np.searchsorted(cuts_s, cen[:, 0]) - 1, 0, nc - 1)
        cj = np.clip(np.searchsorted(cuts_t, cen[:, 1]) - 1, 0, nr - 1)
        self.face_chart = ci * nr + cj
        self.rect = np.array([[cuts_s[i], cuts_t[j], cuts_s[i + 1], cuts_t[j + 1]]
                              for i in range(nc) for j in range(nr)])
        # gutter: the farthest any corner of a chart's triangles reaches outside the chart
        corner = st[faces]                                   # (m, 3, 2)
        r = self.rect[self.face_chart]                       # (m, 4)
        over_s = np.maximum(r[:, None, 0] - corner[..., 0], corner[..., 0] - r[:, None, 2]).max()
        over_t = np.maximum(r[:, None, 1] - corner[..., 1], corner[..., 1] - r[:, None, 3]).max()
        self.gut = np.array([max(over_s, 0.0) * 1.1 + 0.01, max(over_t, 0.0) * 1.1 + 1.0])
        # cells of the atlas: a near-square grid, charts shuffled over them
        gc = int(np.ceil(np.sqrt(self.n)))
        gr = int(np.ceil(self.n / gc))
        self.grid = (gc, gr)
        self.cell_of = rng.permutation(gc * gr)[: self.n]
        self.sym = rng.integers(0, 8, self.n)
        self.pad = 2.0 / size                                # px of empty border per cell
        self.size = size

    def _cell_box(self, c):
        gc, gr = self.grid
        cx, cy = self.cell_of[c] % gc, self.cell_of[c] // gc
        w, hgt = 1.0 / gc, 1.0 / gr
        return np.array([cx * w + self.pad, cy * hgt + self.pad, (cx + 1) * w - self.pad,
                         (cy + 1) * hgt - self.pad])

    def _local(self, c, st):
        r = self.rect[c]
        lo = r[:2] - self.gut
        hi = r[2:] + self.gut
        return (st - lo) / (hi - lo)

    def uv(self, st, faces):
        """Per-corner texture coordinates; (uv (t, 2), faces_uv (m, 3))."""
        key = faces * self.n + self.face_chart[:, None]       # (vertex, chart) pairs
        uniq, inv = np.unique(key.ravel(), return_inverse=True)
        vert, chart = uniq // self.n, uniq % self.n
        uv = np.empty((len(uniq), 2))
        for c in range(self.n):
            sel = chart == c
            ab = _d4(self._local(c, st[vert[sel]]), self.sym[c])
            box = self._cell_box(c)
            uv[sel] = box[:2] + ab * (box[2:] - box[:2])
        return uv, inv.reshape(faces.shape).astype(np.int64)

    def paint(self, colour, background=(0.25, 0.25, 0.25)):
        size = self.size
        uv = _pixel_uv(size)
        img = np.empty((size * size, 3), dtype=np.float32)
        img[:] = background
        gc, gr = self.grid
        cell = (np.minimum((uv[:, 0] * gc).astype(int), gc - 1)
                + gc * np.minimum((uv[:, 1] * gr).astype(int), gr - 1))
        for c in range(self.n):
            sel = np.flatnonzero(cell == self.cell_of[c])
            box = self._cell_box(c)
            # the whole cell, its padding included, shows the chart (extended beyond its
            # gutter), so bilinear lookups near the chart's edge read the right colours
            ab = (uv[sel] - box[:2]) / (box[2:] - box[:2])
            loc = _d4_inv(ab, self.sym[c])
            r = self.rect[c]
            lo, hi = r[:2] - self.gut, r[2:] + self.gut
            img[sel] = colour(lo + loc * (hi - lo))
        return img.reshape(size, size, 3)


# ---------------------------------------------------------------------------------------
# faces and databases
# ---------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class SynthFace:
    """A synthetic scan and its ground truth.

    Attributes
    ----------
    mesh : TexturedMesh
        The posed scan (vertices, faces, texture atlas, 68 landmarks), ``source="<synthetic>"``.
    st : (n, 2) float64
        Canonical coordinates of every scan vertex: the ground-truth correspondence
        (vertices of two scans with equal ``st`` are the same anatomical point).
    identity : (N_IDENTITY,) float64
    expression : (N_EXPRESSION,) float64
    rotation : (3, 3) float64
    translation : (3,) float64
        The pose: ``scan = rotation @ canonical + translation``.
    landmark_st : (68, 2) float64
        Canonical coordinates of the landmarks (:data:`LANDMARK_ST`).
    """

    mesh: TexturedMesh
    st: np.ndarray
    identity: np.ndarray
    expression: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    landmark_st: np.ndarray

    def to_canonical(self, points: np.ndarray) -> np.ndarray:
        """Undo the pose: (k, 3) scan-frame points -> (k, 3) canonical frame."""
        p = np.asarray(points, dtype=np.float64)
        return (p - self.translation) @ self.rotation


def _rotation(yaw, pitch, roll):
    cy, sy = np.cos(yaw), np.sin(yaw)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cr, sr = np.cos(roll), np.sin(roll)
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rx = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    Rz = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1]])
    return Rz @ Rx @ Ry


def random_pose(rng: np.random.Generator, *, max_yaw=30.0, max_pitch=15.0, max_roll=15.0,
                max_shift=100.0):
    """A random rigid pose: uniform yaw / pitch / roll (degrees) and a shift of uniform
    length up to ``max_shift`` mm in a uniform direction.

    Returns
    -------
    rotation : (3, 3) float64
    translation : (3,) float64
    """
    ang = rng.uniform(-1, 1, 3) * np.array([max_yaw, max_pitch, max_roll]) * _DEG
    d = rng.standard_normal(3)
    d /= np.linalg.norm(d)
    return _rotation(*ang), d * rng.uniform(0.0, max_shift)


def random_identity(rng: np.random.Generator, *, scale: float = 1.0) -> np.ndarray:
    """(N_IDENTITY,) identity coefficients ~ N(0, scale^2)."""
    return scale * rng.standard_normal(N_IDENTITY)


def random_expression(rng: np.random.Generator, *, p_active: float = 0.5) -> np.ndarray:
    """(N_EXPRESSION,) expression weights: each active with probability ``p_active``,
    with a uniform weight in [0, 1]."""
    return rng.uniform(0.0, 1.0, N_EXPRESSION) * (rng.uniform(size=N_EXPRESSION) < p_active)


def resolve_pose(pose, rng: np.random.Generator):
    """A pose argument as ``(rotation (3, 3), translation (3,))`` float64.

    ``None``: the identity; ``"random"``: :func:`random_pose` from ``rng``; a
    ``(rotation, translation)`` pair is checked (shapes, proper rotation).
    """
    if pose is None:
        return np.eye(3), np.zeros(3)
    if isinstance(pose, str):
        if pose != "random":
            raise ValueError(f"pose must be None, 'random' or a (rotation, translation) tuple, got {pose!r}")
        return random_pose(rng)
    try:
        R, t = pose
    except (TypeError, ValueError):
        raise ValueError("pose must be None, 'random' or a (rotation, translation) tuple") from None
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    if R.shape != (3, 3) or t.shape != (3,):
        raise ValueError(f"pose rotation must have shape (3, 3) and translation (3,), got {R.shape} "
                         f"and {t.shape}")
    if not (np.allclose(R.T @ R, np.eye(3), atol=1e-6) and np.linalg.det(R) > 0):
        raise ValueError("pose rotation must be a proper rotation matrix (orthonormal, det +1)")
    return R, t


def make_face(*, identity=None, expression=None, n_vertices: int = 30000, mouth_hole: bool = False,
              noise_mm: float = 0.0, pose=None, seed=None, texture_size: int = 1024,
              atlas: str = "contiguous", texture_seed: int | None = None,
              name: str = "synth") -> SynthFace:
    """Make one synthetic textured scan with known ground-truth correspondence.

    The surface is sampled afresh for every scan: a randomly rotated, shifted and
    jittered triangular lattice, laid out nearly isometrically over the (neutral) 3D
    surface and triangulated, so scans differ in topology and vertex placement. The
    density follows the neutral face: an expression stretches the mesh like skin (an
    open mouth without ``mouth_hole`` is spanned by a few large triangles).

    Parameters
    ----------
    identity : (<= N_IDENTITY,) float64, optional
        Identity coefficients (~ N(0, 1)); None = the mean face.
    expression : (<= N_EXPRESSION,) float64, optional
        Expression weights in [0, 1] (:data:`EXPRESSION_NAMES`); None = neutral.
    n_vertices : int
        Target vertex count (the result is within a few percent).
    mouth_hole : bool
        Cut the mouth open along the inner lip lines (a second boundary loop).
    noise_mm : float
        Standard deviation of Gaussian displacement along the vertex normals (also
        applied to the landmarks, along the surface normal).
    pose : None, "random" or (rotation (3, 3), translation (3,))
        Rigid motion applied to the scan: ``scan = R @ canonical + t``. "random": up to
        +-30 deg yaw, +-15 deg pitch and roll, up to 100 mm shift.
    seed : int or numpy Generator, optional
        Everything random about the scan. The sampling, pose, noise and atlas layout
        draw from independent streams, so e.g. the same seed with and without a pose
        gives the same mesh, moved.
    texture_size : int
        Side of the square texture atlas in pixels.
    atlas : "contiguous" or "shuffled"
        "contiguous": ``uv`` is an affine image of ``st``, one uv per vertex.
        "shuffled": the face is cut into 4-8 rectangular charts placed in the atlas
        shuffled, rotated and flipped (triangles on chart boundaries get their own
        uv entries), like a photographic texture atlas.
    texture_seed : int, optional
        Seed of the skin detail (see :func:`texture_color`); default from ``identity``.
    name : str
        ``mesh.name``.

    Returns
    -------
    SynthFace
    """
    if not isinstance(n_vertices, (int, np.integer)) or n_vertices < 500:
        raise ValueError(f"n_vertices must be an integer >= 500, got {n_vertices!r}")
    if not np.isfinite(noise_mm) or noise_mm < 0:
        raise ValueError(f"noise_mm must be >= 0, got {noise_mm!r}")
    if atlas not in ("contiguous", "shuffled"):
        raise ValueError(f"atlas must be 'contiguous' or 'shuffled', got {atlas!r}")
    if not isinstance(texture_size, (int, np.integer)) or not 16 <= texture_size <= 16384:
        raise ValueError(f"texture_size must be an integer in [16, 16384], got {texture_size!r}")
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    # independent streams: switching pose, noise or atlas on or off keeps the meshing
    rng_mesh, rng_pose, rng_noise, rng_atlas = rng.spawn(4)
    a = _pad(identity, N_IDENTITY, "identity")
    e = _pad(expression, N_EXPRESSION, "expression")
    if (e < 0).any() or (e > 1).any():
        raise ValueError(f"expression weights must lie in [0, 1], got {e.tolist()}")
    R, t = resolve_pose(pose, rng_pose)

    # the sampling density follows the neutral face: an open mouth or a smile stretches
    # the mesh like skin (the mouth's membrane gets few, large triangles)
    layout = _Layout(a, np.zeros(N_EXPRESSION))
    st, faces = _triangulate(layout, int(n_vertices), rng_mesh, mouth_hole=mouth_hole)
    # scans list vertices and triangles in no particular order
    perm = rng_mesh.permutation(len(st))
    inv = np.empty_like(perm)
    inv[perm] = np.arange(len(perm))
    st = st[perm]
    faces = inv[faces][rng_mesh.permutation(len(faces))]
    verts = _evaluate(st[:, 0], st[:, 1], a, e)
    lm = _evaluate(LANDMARK_ST[:, 0], LANDMARK_ST[:, 1], a, e)
    if noise_mm > 0:
        verts = verts + rng_noise.normal(0.0, noise_mm, len(verts))[:, None] * vertex_normals(verts, faces)
        lm_n = surface_normals(LANDMARK_ST, identity=a, expression=e)
        lm = lm + rng_noise.normal(0.0, noise_mm, 68)[:, None] * lm_n

    tex_seed = _identity_texture_seed(a) if texture_seed is None else int(texture_seed)
    colour = lambda q: texture_color(q, identity=a, texture_seed=tex_seed)  # noqa: E731
    if atlas == "contiguous":
        uv = _contiguous_uv(st)
        faces_uv = faces.copy()
        image = _paint_contiguous(texture_size, colour)
    else:
        sh = _ShuffledAtlas(rng_atlas, st, faces, texture_size)
        uv, faces_uv = sh.uv(st, faces)
        image = sh.paint(colour)

    mesh = TexturedMesh(vertices=verts @ R.T + t, faces=faces, uv=uv, faces_uv=faces_uv,
                        texture=image, landmarks=lm @ R.T + t, name=name, source="<synthetic>")
    log.debug("synthetic face %s: %d vertices, %d faces, atlas %s", name, len(verts), len(faces), atlas)
    return SynthFace(mesh=mesh, st=st, identity=a, expression=e, rotation=R, translation=t,
                     landmark_st=LANDMARK_ST.copy())


def make_database(n: int, *, seed=0, expressions: bool = False, identity_scale: float = 1.0,
                  **kw) -> list[SynthFace]:
    """``n`` synthetic scans of different random people, each remeshed independently.

    Parameters
    ----------
    n : int
    seed : int
        Seeds identities, expressions and every scan (reproducible).
    expressions : bool
        Give each face a random expression (:func:`random_expression`); else neutral.
    identity_scale : float
        Standard deviation of the identity coefficients.
    **kw
        Passed to :func:`make_face` (``n_vertices``, ``mouth_hole``, ``noise_mm``,
        ``pose``, ``atlas``, ``texture_size``...).

    Returns
    -------
    list of SynthFace
    """
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    children = np.random.SeedSequence(seed).spawn(n)
    out = []
    for i, child in enumerate(children):
        rng = np.random.default_rng(child)
        ident = random_identity(rng, scale=identity_scale)
        expr = random_expression(rng) if expressions else None
        out.append(make_face(identity=ident, expression=expr, seed=rng, name=f"synth_{i:03d}", **kw))
    return out
