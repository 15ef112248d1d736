"""GLSL sources used by :mod:`mmbuild.rasterise` (package data, loaded by :func:`mmbuild.rasterise.load_shader`)."""
