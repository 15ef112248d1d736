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

import numpy as np
from scipy.interpolate import CubicSpline

from mmbuild.landmarks import MIRROR_68

__all__ = ['IDENTITY_NAMES', 'EXPRESSION_NAMES', 'N_IDENTITY', 'N_EXPRESSION', 'S_LIMIT', 'T_RANGE', 'LANDMARK_ST', 's_limit', 'in_domain', 'evaluate', 'surface_normals']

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


_DETAIL_CACHE: dict = {}
