// The GPU preview: a ray march through the regular-grid resampling of the scalar
// (viewer/preprocess/resample.py) with the transfer function as a 1D table, for
// motion only; still images are the exact renderers'. Same camera model as
// viewer/model/camera.py: pixel centres, vertical view angle, eye-space depth.

#if defined VERTEX_SHADER
in vec2 in_corner;          // (0,0) .. (1,1)
out vec2 ndc;               // -1 .. 1, y up in the image
void main() {
    vec2 clip = in_corner * 2.0 - 1.0;
    // texture row 0 holds the image's top row, as in the window's other image textures
    ndc = vec2(clip.x, -clip.y);
    gl_Position = vec4(clip, 0.0, 1.0);
}
#endif

#if defined FRAGMENT_SHADER
uniform sampler3D volume;    // r: scalar (0 outside), g: inside (0/1); linear filtering
uniform sampler2D tf_table;  // (n x 1) rgb = colour, a = tau (extinction per world unit)
uniform vec3 grid_lo;        // world position of grid point (0, 0, 0)
uniform vec3 grid_hi;        // ... of the last grid point
uniform vec3 grid_n;         // points per axis
uniform vec2 tf_span;        // the scalar range the table covers
uniform float tf_n;          // table entries
uniform vec3 eye;
uniform vec3 right;
uniform vec3 up;
uniform vec3 fwd;
uniform vec2 half_extent;    // Camera.screen_scale: at depth 1 (perspective) or world units (parallel)
uniform int parallel;
uniform float step_len;      // world units between samples
uniform int max_steps;
uniform vec3 background;
in vec2 ndc;
out vec4 frag;

vec2 box_hit(vec3 o, vec3 d) {  // entry and exit distances along d through the grid's box
    vec3 inv = 1.0 / d;
    vec3 t0 = (grid_lo - o) * inv, t1 = (grid_hi - o) * inv;
    vec3 tmin = min(t0, t1), tmax = max(t0, t1);
    return vec2(max(max(tmin.x, tmin.y), max(tmin.z, 0.0)), min(min(tmax.x, tmax.y), tmax.z));
}

void main() {
    vec2 p = ndc * half_extent;
    vec3 o = eye, d = fwd;
    if (parallel == 1) o = eye + right * p.x + up * p.y;
    else d = fwd + right * p.x + up * p.y;
    float dl = length(d);
    d /= dl;
    vec2 t = box_hit(o, d);
    vec3 rgb = vec3(0.0);
    float trans = 1.0;
    if (t.x < t.y) {
        vec3 scale = (grid_n - 1.0) / grid_n / (grid_hi - grid_lo);
        vec3 bias = 0.5 / grid_n;
        float a0 = 0.5 / tf_n, a1 = (tf_n - 1.0) / tf_n / max(tf_span.y - tf_span.x, 1e-30);
        float along = t.x + 0.5 * step_len;
        for (int k = 0; k < max_steps && along < t.y && trans > 0.004; ++k, along += step_len) {
            vec3 x = o + d * along;
            vec2 v = texture(volume, (x - grid_lo) * scale + bias).rg;
            if (v.g < 0.5) continue;                 // outside the mesh: empty
            float s = v.r / v.g;                      // the inside neighbours' average
            vec4 c = texture(tf_table, vec2(a0 + (s - tf_span.x) * a1, 0.5));
            float a = 1.0 - exp(-c.a * step_len);
            rgb += trans * a * c.rgb;
            trans *= 1.0 - a;
        }
    }
    frag = vec4(rgb + trans * background, 1.0);   // over the background, like the PNG writer
}
#endif
