// Model explorer (WebGL 1, GLSL ES 1.00): Lambert shading from a light at the camera, plus ambient.
precision mediump float;
varying vec3 v_normal;
varying vec3 v_color;

void main() {
    vec3 n = normalize(v_normal);
    float lambert = abs(n.z);  // two-sided: a scan's inside faces are lit too
    gl_FragColor = vec4(v_color * (0.25 + 0.75 * lambert), 1.0);
}
