"""UV space: Coope placement, cylindrical/spherical projection and layout, moderngl
rasterisation, a scan's UV images, rendering, and resampling onto a template.
"""
