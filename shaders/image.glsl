// The rendered volume: full-resolution tiles where they have arrived (alpha 1),
// the coarse image elsewhere, else the background. Both are already composited
// over the background by the worker, with the PNG writer's arithmetic.

#if defined VERTEX_SHADER
in vec2 in_corner;          // (0,0) .. (1,1), the image's corners
out vec2 uv;                // texture coordinate, v = 0 at the image's top row
void main() {
    uv = vec2(in_corner.x, 1.0 - in_corner.y);
    gl_Position = vec4(in_corner * 2.0 - 1.0, 0.0, 1.0);
}
#endif

#if defined FRAGMENT_SHADER
uniform sampler2D full;      // RGBA8, row 0 = top; alpha = 1 where a tile has arrived
uniform sampler2D coarse;    // RGB8 at a fraction of the resolution
uniform vec3 background;
uniform float use_coarse;    // 0 while no coarse image exists
uniform float use_full;      // 0 while the full texture holds none of this image (cleared lazily)
in vec2 uv;
out vec4 frag;
void main() {
    vec4 f = texture(full, uv) * use_full;
    vec3 c = mix(background, texture(coarse, uv).rgb, use_coarse);
    frag = vec4(mix(c, f.rgb, f.a), 1.0);
}
#endif
