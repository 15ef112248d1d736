#version 330 core
// Writes the barycentric coordinates and (soup triangle index + 1) of the covering triangle.
// Orthographic projection (w = 1) makes the interpolation exactly affine in UV.
in vec3 v_bary;
out vec4 f_out;

void main() {
    f_out = vec4(v_bary, float(gl_PrimitiveID) + 1.0);
}
