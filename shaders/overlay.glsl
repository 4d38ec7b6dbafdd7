// Context overlays (bounding box, boundary wireframe) and the depth pre-pass of the
// boundary surface, with the camera of the rendered image (eye x right, y up, z depth).

#if defined VERTEX_SHADER
#include "camera.glsl"
uniform float depth_bias;
in vec3 in_position;
void main() {
    gl_Position = project_biased(in_position, depth_bias);
}
#endif

#if defined FRAGMENT_SHADER
uniform vec4 color;
out vec4 frag;
void main() {
    frag = color;
}
#endif
