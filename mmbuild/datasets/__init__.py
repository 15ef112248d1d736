"""Data for demos, tests and benchmarks: synthetic faces, scan folders of them, ICT-FaceKit
samples, and correspondence metrics.
"""
