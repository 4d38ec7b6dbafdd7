// Exact emission-absorption integration of one ray segment (DESIGN.md section 2).
//
// Inside a cell the scalar is linear along the ray, so a segment is given by
// (s_front, s_back, length). The transfer function table holds the union of the
// colour and opacity control points as float8 (s, r, g, b, tau, 0, 0, 0), sorted
// by s; between two entries c and tau are linear, outside them constant. The
// segment is split at every table entry it crosses; on each piece, with
// gf = tau_front * len and gb = tau_back * len,
//     zeta  = exp(-(gf + gb) / 2)                      (transmittance)
//     Psi   = integral_0^1 exp(-gf*u - (gb - gf)*u^2/2) du
//     C     = c_front * (1 - Psi) + c_back * (Psi - zeta)
// which is Moreland & Angel's partial pre-integration (2004) with Psi evaluated
// in closed form (erfcx for increasing tau, Dawson's integral for decreasing
// tau, a Taylor series for small optical depth) instead of a lookup table.
#ifndef UGVIEW_INTEGRATE_H
#define UGVIEW_INTEGRATE_H

#ifdef cl_khr_fp64
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
typedef double real;
#define R(x) ((double)(x))
#define ERFCX_DIRECT 26.0
#else
typedef float real;
#define R(x) ((float)(x))
#define ERFCX_DIRECT 9.0f
#endif

#define UG_SQRT_PI R(1.7724538509055159)
#define UG_OPAQUE 0.999f

// Scaled complementary error function exp(x^2) erfc(x), x >= 0.
inline real ug_erfcx(real x) {
    if (x < ERFCX_DIRECT) return exp(x * x) * erfc(x);
    real r = R(1.0) / (x * x);
    return (R(1.0) - R(0.5) * r * (R(1.0) - R(1.5) * r * (R(1.0) - R(2.5) * r))) / (x * UG_SQRT_PI);
}

// Dawson's integral F(x) = exp(-x^2) integral_0^x exp(t^2) dt, x >= 0
// (Rybicki's method, Numerical Recipes 6.10; relative error ~2e-7).
inline real ug_dawson(real x) {
    if (x < R(0.2)) {
        real x2 = x * x;
        return x * (R(1.0) - R(2.0 / 3.0) * x2 * (R(1.0) - R(0.4) * x2 * (R(1.0) - R(2.0 / 7.0) * x2)));
    }
    if (x > R(50.0)) {
        real r = R(0.5) / (x * x);
        return R(0.5) / x * (R(1.0) + r * (R(1.0) + R(3.0) * r));
    }
    const real H = R(0.4);
    int n0 = 2 * (int)(R(0.5) * x / H + R(0.5));
    real xp = x - (real)n0 * H;
    real e1 = exp(R(2.0) * xp * H);
    real e2 = e1 * e1;
    real d1 = (real)(n0 + 1);
    real d2 = d1 - R(2.0);
    real sum = R(0.0);
    for (int i = 0; i < 6; i++) {
        real c = exp(-((R(2.0) * i + R(1.0)) * H) * ((R(2.0) * i + R(1.0)) * H));
        sum += c * (e1 / d1 + R(1.0) / (d2 * e1));
        d1 += R(2.0);
        d2 -= R(2.0);
        e1 *= e2;
    }
    return R(0.5641895835477563) * exp(-xp * xp) * sum;
}

// Psi(gf, gb) = integral_0^1 exp(-gf u - (gb - gf) u^2 / 2) du, gf, gb >= 0.
inline real ug_psi(real gf, real gb) {
    real big = fmax(gf, gb);
    if (big <= R(0.1)) {  // Taylor series of exp(-T), T = a u + b u^2 <= 0.1; error < 1e-7
        real a = gf, b = R(0.5) * (gb - gf);
        real m1 = a / R(2.0) + b / R(3.0);
        real m2 = a * a / R(3.0) + a * b / R(2.0) + b * b / R(5.0);
        real m3 = a * a * a / R(4.0) + R(0.6) * a * a * b + R(0.5) * a * b * b + b * b * b / R(7.0);
        real m4 = a * a * a * a / R(5.0) + R(2.0 / 3.0) * a * a * a * b + R(6.0 / 7.0) * a * a * b * b
                + R(0.5) * a * b * b * b + b * b * b * b / R(9.0);
        return R(1.0) - m1 + m2 / R(2.0) - m3 / R(6.0) + m4 / R(24.0);
    }
    real zeta = exp(-R(0.5) * (gf + gb));
    real delta = gb - gf;
    if (fabs(delta) < R(1e-6) * big) {  // constant extinction
        return (R(1.0) - zeta) / (R(0.5) * (gf + gb));
    }
    real q = sqrt(R(2.0) * fabs(delta));
    if (delta > R(0.0)) {
        return UG_SQRT_PI / q * (ug_erfcx(gf / q) - zeta * ug_erfcx(gb / q));
    }
    return R(2.0) / q * (ug_dawson(gf / q) - zeta * ug_dawson(gb / q));
}

// Colour and extinction of the transfer function at s, clamped outside the table.
inline float4 ug_tf_at(__global const float8 *tf, int n, float s) {
    if (s <= tf[0].s0) return (float4)(tf[0].s1, tf[0].s2, tf[0].s3, tf[0].s4);
    if (s >= tf[n - 1].s0) return (float4)(tf[n - 1].s1, tf[n - 1].s2, tf[n - 1].s3, tf[n - 1].s4);
    int lo = 0, hi = n - 1;  // tf[lo].s0 < s < tf[hi].s0
    while (hi - lo > 1) {
        int mid = (lo + hi) >> 1;
        if (tf[mid].s0 <= s) lo = mid; else hi = mid;
    }
    float t = (s - tf[lo].s0) / (tf[hi].s0 - tf[lo].s0);
    float4 a = (float4)(tf[lo].s1, tf[lo].s2, tf[lo].s3, tf[lo].s4);
    float4 b = (float4)(tf[hi].s1, tf[hi].s2, tf[hi].s3, tf[hi].s4);
    return mix(a, b, t);
}

// Accumulated colour (premultiplied) and transmittance of a ray, front to back.
typedef struct { float3 rgb; float T; } ug_ray;

inline void ug_piece(ug_ray *ray, float4 cf, float4 cb, float len) {
    real gf = R(cf.w) * R(len), gb = R(cb.w) * R(len);
    if (gf + gb <= R(0.0)) return;
    real zeta = exp(-R(0.5) * (gf + gb));
    real psi = ug_psi(gf, gb);
    float wf = (float)(R(1.0) - psi), wb = (float)(psi - zeta);
    ray->rgb += ray->T * (cf.xyz * wf + cb.xyz * wb);
    ray->T *= (float)zeta;
}

// Composite one segment: scalar linear from sf to sb over world length len.
inline void ug_segment(ug_ray *ray, __global const float8 *tf, int n, float sf, float sb, float len) {
    if (!(len > 0.0f)) return;
    float4 cf = ug_tf_at(tf, n, sf);
    float ds = sb - sf;
    if (ds == 0.0f) {
        ug_piece(ray, cf, cf, len);
        return;
    }
    // walk the table entries strictly between sf and sb, in ray order
    int step = ds > 0.0f ? 1 : -1;
    int k;
    if (step > 0) { k = 0; while (k < n && tf[k].s0 <= sf) k++; }
    else { k = n - 1; while (k >= 0 && tf[k].s0 >= sf) k--; }
    float u0 = 0.0f;
    for (; k >= 0 && k < n; k += step) {
        float sk = tf[k].s0;
        if (step > 0 ? sk >= sb : sk <= sb) break;
        float u1 = (sk - sf) / ds;
        float4 ck = (float4)(tf[k].s1, tf[k].s2, tf[k].s3, tf[k].s4);
        ug_piece(ray, cf, ck, len * (u1 - u0));
        cf = ck;
        u0 = u1;
    }
    ug_piece(ray, cf, ug_tf_at(tf, n, sb), len * (1.0f - u0));
}

#endif
