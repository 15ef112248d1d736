"""Functional maps between face meshes: pairwise, groupwise (cycle-consistent), point-to-point.

Implements sections 2, 3, 5 and 6 of *Functional Faces: Groupwise Dense Correspondence
using Functional Maps* (equations 2, 5, 8, 9), with an orientation-preserving term
(Ren, Poulenard, Wonka & Ovsjanikov 2018) so that bilaterally symmetric faces are never
matched left-to-right, and ZoomOut refinement (Melzi et al. 2019).

Everything here takes arrays: Laplace-Beltrami eigenvalues ``evals (k,)``, M-orthonormal
eigenvectors ``evecs (n, k)`` and the mass matrix ``mass (n, n)`` (sparse) of each mesh
(see :mod:`mmbuild.geometry.laplacian`), descriptor values ``F (n, t)`` or their spectral
coefficients ``A (k, t)``.

Directions
----------
``C_21`` has shape ``(k2, k1)`` and maps functions on mesh 1 to functions on mesh 2:
if ``a`` holds the coefficients of ``f`` on mesh 1, ``C_21 @ a`` holds those of its image
on mesh 2 (the paper's ``C_{2<-1}``).  ``p2p_21`` has shape ``(n2,)``: ``p2p_21[i]`` is
the vertex of mesh 1 matched to vertex ``i`` of mesh 2.  A point map ``T: 2 -> 1``
transports functions the other way, ``f -> f o T`` (1 to 2), hence
``C_21 = evecs_2.T @ mass_2 @ evecs_1[p2p_21]`` (:func:`~mmbuild.correspond.fmaps.pointmaps.fmap_from_p2p`).  Conversely the
delta function at vertex ``x`` of mesh 1 has coefficients ``evecs_1[x]`` (lumped mass),
its image has coefficients ``C_21 @ evecs_1[x]``, and ``p2p_21[y]`` is the vertex ``x``
whose image is nearest to ``evecs_2[y]`` (:func:`p2p_from_fmap`; section 6).

Normalisation of the objectives
-------------------------------
So that the weights are unit-free and do not depend on the number of functions, all
objectives use

* descriptor coefficients of functions scaled to unit L2 norm on their own mesh
  (:func:`descriptor_coefficients`), the function term divided by the number ``t`` of
  functions;
* eigenvalues divided by one common scale, the largest eigenvalue in use over all the
  shapes (so that the commutativity mask lies in ``[0, 1]``; the meshes must share
  units);
* orientation operators divided, per function, by one common Frobenius norm over the
  two meshes, the term divided by the number of orientation functions.

Where this departs from the paper
---------------------------------
* Equation 8 prints the commutativity term as ``Q_j C_ij - C_ij Q_i``; for ``C_ij``
  mapping shape ``j`` to shape ``i`` the operator identity is ``Q_i C_ij = C_ij Q_j``,
  which is what is minimised.
* The unconstrained groupwise objective with ``C_ij = C_i1 C_j1^{-1}`` is not linear in
  the unknowns; :func:`groupwise_maps` solves its latent-space form
  ``||T_i A_i - T_j A_j||`` (equal to equation 2 for orthonormal maps) exactly by
  linear least squares.  The orthonormal variant minimises equation 8 itself.
* Added: the orientation-preserving term in :func:`pairwise_map` (the paper relies on
  landmark and texture functions to tell left from right), and ZoomOut refinement
  (:func:`zoomout`), which measured better than spectral ICP.
"""

from mmbuild.correspond.fmaps.filters import (CycleCheck, DistanceTest, cycle_consistent,  # noqa: F401
                                              fmap_distance_test, fmap_region)
from mmbuild.correspond.fmaps.groupwise import GroupwiseMaps, groupwise_maps, nearest_orthogonal  # noqa: F401
from mmbuild.correspond.fmaps.pairwise import (descriptor_coefficients, fmap_energy,  # noqa: F401
                                               orientation_operators, pairwise_map)
from mmbuild.correspond.fmaps.pointmaps import fmap_from_p2p, mutual_nearest, p2p_from_fmap  # noqa: F401
from mmbuild.correspond.fmaps.refine import Refinement, spectral_icp, zoomout  # noqa: F401

__all__ = ['descriptor_coefficients', 'orientation_operators', 'pairwise_map', 'fmap_energy', 'GroupwiseMaps', 'groupwise_maps', 'nearest_orthogonal', 'p2p_from_fmap', 'mutual_nearest', 'fmap_from_p2p', 'Refinement', 'zoomout', 'spectral_icp', 'DistanceTest', 'fmap_distance_test', 'fmap_region', 'CycleCheck', 'cycle_consistent']
