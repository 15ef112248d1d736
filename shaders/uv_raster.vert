#version 330 core
// Triangle soup in normalised UV: in_position = (u, v, depth01), one vertex per corner.
// Corner k of each triangle carries the barycentric unit vector e_k.
in vec3 in_position;
out vec3 v_bary;

void main() {
    int corner = gl_VertexID % 3;
    v_bary = vec3(corner == 0, corner == 1, corner == 2);
    // u, v in [0, 1] -> NDC [-1, 1]; depth01 = 0 for the outermost surface (kept by LESS).
    gl_Position = vec4(in_position.xy * 2.0 - 1.0, in_position.z * 2.0 - 1.0, 1.0);
}
