// Dear ImGui's draw lists: 2-D vertices in display pixels, one texture per command.

#if defined VERTEX_SHADER
uniform mat4 projection;
in vec2 Position;
in vec2 UV;
in vec4 Color;
out vec2 frag_uv;
out vec4 frag_color;
void main() {
    frag_uv = UV;
    frag_color = Color;
    gl_Position = projection * vec4(Position.xy, 0.0, 1.0);
}
#endif

#if defined FRAGMENT_SHADER
uniform sampler2D Texture;
in vec2 frag_uv;
in vec4 frag_color;
out vec4 out_color;
void main() {
    out_color = frag_color * texture(Texture, frag_uv.st);
}
#endif
