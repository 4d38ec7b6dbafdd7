// MIR step 3 (docs/design.md section 4): composite each pixel's sorted segments.
//
// One work item per pixel of a run of consecutive pixels [pix0, pix0 + npix).
// The records (sorted by pixel, then z_front) may be any contiguous piece of
// the sorted intersection file: the work item finds its pixel's first record
// by binary search and continues the ray state it is given (premultiplied rgb,
// transmittance T), so a pixel whose segments straddle two pieces is simply
// composited in two launches. Each segment is integrated exactly by
// ug_segment (split at every colour and opacity control point); the gaps
// between segments (a non-convex mesh) contribute nothing; a ray stops once
// its opacity reaches UG_OPAQUE.
#include "integrate.h"

typedef struct {
    uint zkey, pixel;
    float zb, sf, sb;
} mir_record;

UG_INLINE float mir_unsortable(uint k) {  // inverse of mir_sortable / sortable_f32
    return as_float((k >> 31) ? (k & 0x7fffffffu) : ~k);
}

// first index in [0, n) whose pixel is >= p
UG_INLINE ulong mir_lower_bound(__global const mir_record *rec, ulong n, uint p) {
    ulong lo = 0, hi = n;
    while (lo < hi) {
        ulong mid = (lo + hi) >> 1;
        if (rec[mid].pixel < p) lo = mid + 1; else hi = mid;
    }
    return lo;
}

// Composite pixel p's records [r, n) (stopping at the first record of another pixel) onto ray.
// cam: s0 sx, s1 sy, s2 parallel (0/1)
UG_INLINE ug_ray mir_ray_composite(__global const mir_record *rec, ulong r, ulong n, uint p, int W, int H,
                                   float4 cam, __global const float8 *tf, int ntf, ug_ray ray) {
    if (ray.T < 1.0f - UG_OPAQUE) return ray;
    int i = (int)(p % (uint)W), j = (int)(p / (uint)W);
    float X = (2.0f * (i + 0.5f) / W - 1.0f) * cam.s0;
    float Y = (1.0f - 2.0f * (j + 0.5f) / H) * cam.s1;
    float dl = cam.s2 != 0.0f ? 1.0f : sqrt(X * X + Y * Y + 1.0f);  // |d| with d.z == 1
    int hint = 0;  // TF table index, carried along the ray (neighbouring segments share a scalar)
    for (; r < n && rec[r].pixel == p; r++) {
        mir_record s = rec[r];
        ug_segment_from(&ray, tf, ntf, s.sf, s.sb, (s.zb - mir_unsortable(s.zkey)) * dl, &hint);
        if (ray.T < 1.0f - UG_OPAQUE) break;
    }
    return ray;
}

// cam: s0 sx, s1 sy, s2 parallel (0/1)
// state[sbase + k] is the ray state of pixel pix0 + k
__kernel void mir_composite(__global const mir_record *rec, ulong n, uint pix0, int npix, int W, int H,
                            float4 cam, __global const float8 *tf, int ntf, __global float4 *state,
                            int sbase) {
    int k = get_global_id(0);
    if (k >= npix) return;
    uint p = pix0 + (uint)k;
    ug_ray ray;
    float4 st = state[sbase + k];
    ray.rgb = st.xyz;
    ray.T = st.w;
    if (ray.T < 1.0f - UG_OPAQUE) return;
    ulong r = mir_lower_bound(rec, n, p);
    if (r >= n || rec[r].pixel != p) return;
    ray = mir_ray_composite(rec, r, n, p, W, H, cam, tf, ntf, ray);
    state[sbase + k] = (float4)(ray.rgb, ray.T);
}

// The records all resident, with first[p] the first record of pixel p (first[W * H] = n).
__kernel void mir_composite_resident(__global const mir_record *rec, __global const ulong *first, uint pix0,
                                     int npix, int W, int H, float4 cam, __global const float8 *tf, int ntf,
                                     __global float4 *state) {
    int k = get_global_id(0);
    if (k >= npix) return;
    uint p = pix0 + (uint)k;
    ug_ray ray;
    float4 st = state[k];
    ray.rgb = st.xyz;
    ray.T = st.w;
    ray = mir_ray_composite(rec, first[p], first[p + 1], p, W, H, cam, tf, ntf, ray);
    state[k] = (float4)(ray.rgb, ray.T);
}

// ---- another field or step (viewer/render/mir_fields.py): each segment's scalars are
// re-interpolated from vals (the vertex values of that field and step) with the entry's
// interp row of it: the cell's 4 vertex ids and the front and back weights, 3 each in u16
// fixed point (the 4th is 65535 minus the others).
typedef struct {
    uint v[4];
    ushort w[6];
} mir_interp;

UG_INLINE float mir_value_at(__global const float *vals, const mir_interp *a, int o) {
    uint q0 = a->w[o], q1 = a->w[o + 1], q2 = a->w[o + 2];
    uint q3 = 65535u - q0 - q1 - q2;
    const float u = 1.0f / 65535.0f;
    return ((float)q0 * u) * vals[a->v[0]] + ((float)q1 * u) * vals[a->v[1]] +
           ((float)q2 * u) * vals[a->v[2]] + ((float)q3 * u) * vals[a->v[3]];
}

UG_INLINE ug_ray mir_ray_composite_fields(__global const mir_record *rec, __global const mir_interp *aux,
                                          __global const float *vals, ulong r, ulong n, uint p, int W, int H,
                                          float4 cam, __global const float8 *tf, int ntf, ug_ray ray) {
    if (ray.T < 1.0f - UG_OPAQUE) return ray;
    int i = (int)(p % (uint)W), j = (int)(p / (uint)W);
    float X = (2.0f * (i + 0.5f) / W - 1.0f) * cam.s0;
    float Y = (1.0f - 2.0f * (j + 0.5f) / H) * cam.s1;
    float dl = cam.s2 != 0.0f ? 1.0f : sqrt(X * X + Y * Y + 1.0f);
    int hint = 0;
    for (; r < n && rec[r].pixel == p; r++) {
        mir_record s = rec[r];
        mir_interp a = aux[r];
        ug_segment_from(&ray, tf, ntf, mir_value_at(vals, &a, 0), mir_value_at(vals, &a, 3),
                        (s.zb - mir_unsortable(s.zkey)) * dl, &hint);
        if (ray.T < 1.0f - UG_OPAQUE) break;
    }
    return ray;
}

// mir_composite with re-interpolated scalars; aux[k] belongs to rec[k]. The records and interp
// rows start rec_off and aux_off bytes into their buffers (whole file blocks read as they are)
__kernel void mir_composite_fields(__global const uchar *rec_raw, __global const uchar *aux_raw, ulong n,
                                   uint pix0, int npix, int W, int H, float4 cam, __global const float8 *tf,
                                   int ntf, __global float4 *state, int sbase, __global const float *vals,
                                   uint rec_off, uint aux_off) {
    int k = get_global_id(0);
    if (k >= npix) return;
    __global const mir_record *rec = (__global const mir_record *)(rec_raw + rec_off);
    __global const mir_interp *aux = (__global const mir_interp *)(aux_raw + aux_off);
    uint p = pix0 + (uint)k;
    ug_ray ray;
    float4 st = state[sbase + k];
    ray.rgb = st.xyz;
    ray.T = st.w;
    if (ray.T < 1.0f - UG_OPAQUE) return;
    ulong r = mir_lower_bound(rec, n, p);
    if (r >= n || rec[r].pixel != p) return;
    ray = mir_ray_composite_fields(rec, aux, vals, r, n, p, W, H, cam, tf, ntf, ray);
    state[sbase + k] = (float4)(ray.rgb, ray.T);
}

// mir_composite_resident with re-interpolated scalars
__kernel void mir_composite_fields_resident(__global const mir_record *rec, __global const mir_interp *aux,
                                            __global const ulong *first, uint pix0, int npix, int W, int H,
                                            float4 cam, __global const float8 *tf, int ntf,
                                            __global float4 *state, __global const float *vals) {
    int k = get_global_id(0);
    if (k >= npix) return;
    uint p = pix0 + (uint)k;
    ug_ray ray;
    float4 st = state[k];
    ray.rgb = st.xyz;
    ray.T = st.w;
    ray = mir_ray_composite_fields(rec, aux, vals, first[p], first[p + 1], p, W, H, cam, tf, ntf, ray);
    state[k] = (float4)(ray.rgb, ray.T);
}

// One band of the banded build (viewer/render/mir_band.py): the band's records sorted, first[k]
// the first record of pixel pix0 + k (first[npix]: their count); rgba[k] = (rgb, 1 - T) of a ray
// starting clear, as the host turns the state of mir_composite into the image.
__kernel void mir_composite_band(__global const mir_record *rec, __global const uint *first, uint pix0, int npix,
                                 int W, int H, float4 cam, __global const float8 *tf, int ntf,
                                 __global float4 *rgba) {
    int k = get_global_id(0);
    if (k >= npix) return;
    ug_ray ray;
    ray.rgb = (float3)(0.0f, 0.0f, 0.0f);
    ray.T = 1.0f;
    ray = mir_ray_composite(rec, first[k], first[k + 1], pix0 + (uint)k, W, H, cam, tf, ntf, ray);
    rgba[k] = (float4)(ray.rgb, 1.0f - ray.T);
}

// A piece of whole rows streamed from the cache file (MirView's streamed composite): the records
// of pixels pix0 .. pix0 + npix, no pixel's segments in another piece; rgba[obase + k] = (rgb, 1 - T)
// of pixel pix0 + k's ray, starting clear.
__kernel void mir_composite_piece(__global const mir_record *rec, ulong n, uint pix0, int npix, int W, int H,
                                  float4 cam, __global const float8 *tf, int ntf, __global float4 *rgba,
                                  int obase) {
    int k = get_global_id(0);
    if (k >= npix) return;
    uint p = pix0 + (uint)k;
    ug_ray ray;
    ray.rgb = (float3)(0.0f, 0.0f, 0.0f);
    ray.T = 1.0f;
    ulong r = mir_lower_bound(rec, n, p);
    if (r < n && rec[r].pixel == p) ray = mir_ray_composite(rec, r, n, p, W, H, cam, tf, ntf, ray);
    rgba[obase + k] = (float4)(ray.rgb, 1.0f - ray.T);
}
