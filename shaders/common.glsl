// Shared by the window's programs: premultiplied RGBA over an opaque background
// (render_api.md: rgb + (1 - alpha) * background, the same as the image sinks).
vec3 over_background(vec4 premultiplied, vec3 background) {
    return premultiplied.rgb + (1.0 - premultiplied.a) * background;
}
