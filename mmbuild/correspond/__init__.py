"""Correspondence without (or beyond) landmarks: descriptors, functional maps, landmark
transfer, feature matches and the optional extrinsic registration.
"""
