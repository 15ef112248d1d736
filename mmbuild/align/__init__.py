"""Alignment in UV space: pixel maps and warps, thin-plate splines, optical flow, and the
groupwise alignment of a set of scans.
"""
