// Context overlays (bounding box, boundary wireframe) and the depth pre-pass of the
// boundary surface, with the camera of the rendered image (eye x right, y up, z depth).

#if defined VERTEX_SHADER
uniform mat4 mvp;            // world -> clip, the same projection as Camera.project
uniform float depth_bias;    // pulls lines towards the eye so edges on the surface pass the test
in vec3 in_position;
void main() {
    vec4 p = mvp * vec4(in_position, 1.0);
    p.z -= depth_bias * p.w;
    gl_Position = p;
}
#endif

#if defined FRAGMENT_SHADER
uniform vec4 color;
out vec4 frag;
void main() {
    frag = color;
}
#endif
