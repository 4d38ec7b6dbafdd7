// Small math helpers for the kernels, always inlined.
//
// PoCL (the CPU driver of tests and CI) links its builtin library after optimizing the kernel,
// so fmin, fmax, clamp, dot, cross, ceil, floor, min, max, mix ... stay out-of-line calls there
// (perf showed a third of kernel 1 in _cl_fmin / _cl_fmax alone), and it does not inline our
// own `inline` functions either. These replacements compile to single instructions on every
// driver. NaN handling: ug_fmin(a, b) / ug_fmax(a, b) return b when a is NaN (as fmin / fmax)
// but a when b is NaN; callers pass a value that cannot be NaN second where it matters.
#ifndef UGVIEW_UGMATH_H
#define UGVIEW_UGMATH_H

#define UG_INLINE inline __attribute__((always_inline))
#define UG_OVL UG_INLINE __attribute__((overloadable))

UG_OVL float ug_fmin(float a, float b) { return b < a ? b : a; }
UG_OVL float ug_fmax(float a, float b) { return b > a ? b : a; }
UG_OVL double ug_fmin(double a, double b) { return b < a ? b : a; }
UG_OVL double ug_fmax(double a, double b) { return b > a ? b : a; }
UG_OVL int ug_min(int a, int b) { return b < a ? b : a; }
UG_OVL int ug_max(int a, int b) { return b > a ? b : a; }
UG_OVL float ug_clamp(float x, float lo, float hi) { return x < lo ? lo : (x > hi ? hi : x); }
UG_OVL int ug_clamp(int x, int lo, int hi) { return x < lo ? lo : (x > hi ? hi : x); }
UG_OVL float ug_fabs(float x) { return as_float(as_uint(x) & 0x7fffffffu); }
UG_OVL double ug_fabs(double x) { return x < 0.0 ? -x : x; }
UG_OVL float ug_dot(float3 a, float3 b) { return a.x * b.x + a.y * b.y + a.z * b.z; }
UG_OVL float3 ug_cross(float3 a, float3 b) {
    return (float3)(a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x);
}
UG_OVL float4 ug_mix(float4 a, float4 b, float t) { return a + (b - a) * t; }
// floor and ceil of pixel coordinates: exact for |x| <= 1e9, saturating beyond (and 0 for NaN).
UG_OVL float ug_floor(float x) {
    x = x == x ? ug_clamp(x, -1e9f, 1e9f) : 0.0f;
    int t = (int)x;
    return (float)(t - ((float)t > x));
}
UG_OVL float ug_ceil(float x) {
    x = x == x ? ug_clamp(x, -1e9f, 1e9f) : 0.0f;
    int t = (int)x;
    return (float)(t + ((float)t < x));
}

#endif
