"""Mesh geometry: topology, the cotangent Laplacian and its eigenbasis, curvature, geodesics.
"""
