// Model explorer (WebGL 1, GLSL ES 1.00): a shaded, coloured mesh seen by an orbit camera.
attribute vec3 a_position;
attribute vec3 a_normal;
attribute vec3 a_color;
uniform mat4 u_view;        // model -> camera (rotation about the mesh centre, then back off)
uniform mat4 u_projection;  // camera -> clip
varying vec3 v_normal;
varying vec3 v_color;

void main() {
    v_normal = (u_view * vec4(a_normal, 0.0)).xyz;
    v_color = a_color;
    gl_Position = u_projection * u_view * vec4(a_position, 1.0);
}
