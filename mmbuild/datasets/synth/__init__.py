"""Synthetic faces with known correspondence: an analytic surface over a cylinder-like
(s, t) domain, a procedural skin texture, and meshes triangulated at any density.
"""

from mmbuild.datasets.synth.faces import (SynthFace, inner_lip_lines, make_database, make_face,  # noqa: F401
                                          random_expression, random_identity, random_pose, resolve_pose)
from mmbuild.datasets.synth.surface import (EXPRESSION_NAMES, IDENTITY_NAMES, LANDMARK_ST, N_EXPRESSION,  # noqa: F401
                                            N_IDENTITY, S_LIMIT, T_RANGE, evaluate, in_domain, s_limit, surface_normals)
from mmbuild.datasets.synth.texture import texture_color  # noqa: F401

__all__ = ['IDENTITY_NAMES', 'EXPRESSION_NAMES', 'N_IDENTITY', 'N_EXPRESSION', 'S_LIMIT', 'T_RANGE', 'LANDMARK_ST', 's_limit', 'in_domain', 'evaluate', 'surface_normals', 'texture_color', 'SynthFace', 'inner_lip_lines', 'resolve_pose', 'random_identity', 'random_expression', 'random_pose', 'make_face', 'make_database']
