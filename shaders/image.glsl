// The rendered volume: full-resolution tiles where they have arrived, the coarse
// image elsewhere, composited over the transfer function's background.
#include "common.glsl"

#if defined VERTEX_SHADER
in vec2 in_corner;          // (0,0) .. (1,1), the image's corners
out vec2 uv;                // texture coordinate, v = 0 at the image's top row
void main() {
    uv = vec2(in_corner.x, 1.0 - in_corner.y);
    gl_Position = vec4(in_corner * 2.0 - 1.0, 0.0, 1.0);
}
#endif

#if defined FRAGMENT_SHADER
uniform sampler2D full;      // premultiplied RGBA float, row 0 = top
uniform sampler2D coarse;    // the same at a fraction of the resolution
uniform sampler2D coverage;  // 1 where a full-resolution tile has arrived
uniform vec3 background;
uniform float use_coarse;    // 0 when no coarse image exists
in vec2 uv;
out vec4 frag;
void main() {
    vec4 f = texture(full, uv);
    vec4 c = texture(coarse, uv) * use_coarse;
    float k = texture(coverage, uv).r;
    frag = vec4(over_background(mix(c, f, k), background), 1.0);
}
#endif
