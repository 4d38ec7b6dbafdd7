// World -> clip with the rendered image's camera (viewer.app.overlays.view_projection),
// pulled towards the eye by `bias` (in clip w units) so lines on a surface pass the depth test.
uniform mat4 mvp;

vec4 project_biased(vec3 world, float bias) {
    vec4 p = mvp * vec4(world, 1.0);
    p.z -= bias * p.w;
    return p;
}
