// Ray / tetrahedron intersection in eye space, watertight across shared faces.
//
// Eye space: x right, y up, z = depth along the view direction. A ray is
// p(z) = o + z * d with d.z == 1, so the ray parameter is the eye depth.
// Each face plane is computed from its three vertices taken in a canonical
// order (lexicographic by world coordinates), so the two cells sharing a face
// compute bitwise the same plane, up to an exact sign flip: the depth at which
// a ray leaves one cell is exactly the depth at which it enters the next.
// A ray lying exactly in face planes (along shared faces or edges) is decided
// by simulation of simplicity: the ray origin is moved by an infinitesimal
// eps * x_eye + eps^2 * y_eye, so exactly one of the cells around a face or an
// edge claims it (no crack, no double counting).
#ifndef UGVIEW_RAYTET_H
#define UGVIEW_RAYTET_H

#include "ugmath.h"

typedef struct {
    float3 n[4];   // outward face normals (face i is opposite vertex i)
    float h[4];    // plane offsets: inside is ug_dot(n, p) <= h
    float w[4];    // 1 / (h - ug_dot(n, v_i)): barycentric lambda_i = (h - ug_dot(n, p)) * w
    float s[4];    // vertex scalars
} ug_tet;

UG_INLINE int ug_before(float3 a, float3 b) {  // lexicographic a < b
    if (a.x != b.x) return a.x < b.x;
    if (a.y != b.y) return a.y < b.y;
    return a.z < b.z;
}

// v: eye-space vertices; key: world-space vertices (for the canonical order).
// Returns 0 for a degenerate (flat) cell.
UG_INLINE int ug_tet_setup(const float3 v[4], const float3 key[4], const float s[4], ug_tet *t) {
    for (int i = 0; i < 4; i++) {
        int a = (i + 1) & 3, b = (i + 2) & 3, c = (i + 3) & 3;
        int tmp;
        if (ug_before(key[b], key[a])) { tmp = a; a = b; b = tmp; }
        if (ug_before(key[c], key[b])) { tmp = b; b = c; c = tmp; }
        if (ug_before(key[b], key[a])) { tmp = a; a = b; b = tmp; }
        float3 n = ug_cross(v[b] - v[a], v[c] - v[a]);
        float h = ug_dot(n, v[a]);
        float hv = h - ug_dot(n, v[i]);
        if (hv == 0.0f) return 0;
        int flip = hv < 0.0f;   // the opposite vertex must lie inside: ug_dot(n, v_i) < h
        t->n[i] = flip ? -n : n;
        t->h[i] = flip ? -h : h;
        t->w[i] = 1.0f / (flip ? -hv : hv);
        t->s[i] = s[i];
    }
    return 1;
}

UG_INLINE float ug_scalar_at(const ug_tet *t, float3 p) {
    float s = 0.0f, wsum = 0.0f;
    for (int i = 0; i < 4; i++) {
        float l = ug_clamp((t->h[i] - ug_dot(t->n[i], p)) * t->w[i], 0.0f, 1.0f);
        s += l * t->s[i];
        wsum += l;
    }
    return wsum > 0.0f ? s / wsum : t->s[0];
}

// Scalar at depth z from the face terms of ug_tet_ray: lambda_i = (num_i - z den_i) w_i,
// the same barycentric as ug_scalar_at(o + z d) without a dot product per face.
UG_INLINE float ug_scalar_on_ray(const ug_tet *t, const float num[4], const float den[4], float z) {
    float s = 0.0f, wsum = 0.0f;
    for (int i = 0; i < 4; i++) {
        float l = ug_clamp((num[i] - z * den[i]) * t->w[i], 0.0f, 1.0f);
        s += l * t->s[i];
        wsum += l;
    }
    return wsum > 0.0f ? s / wsum : t->s[0];
}

// Intersect ray o + z d (z >= znear) with the cell. On a hit returns 1 and the
// front/back depths and scalars.
UG_INLINE int ug_tet_ray(const ug_tet *t, float3 o, float3 d, float znear,
                      float *zf, float *zb, float *sf, float *sb) {
    float zin = znear, zout = INFINITY;
    float num[4], den[4];
    for (int i = 0; i < 4; i++) {
        den[i] = ug_dot(t->n[i], d);
        num[i] = t->h[i] - ug_dot(t->n[i], o);
        if (den[i] < 0.0f) zin = ug_fmax(zin, num[i] / den[i]);
        else if (den[i] > 0.0f) zout = ug_fmin(zout, num[i] / den[i]);
        else if (num[i] < 0.0f) return 0;
        else if (num[i] == 0.0f) {  // ray inside the plane: perturbed origin decides
            float3 n = t->n[i];
            if (!(n.x < 0.0f || (n.x == 0.0f && n.y < 0.0f))) return 0;
        }
    }
    if (!(zin < zout)) return 0;
    *zf = zin;
    *zb = zout;
    *sf = ug_scalar_on_ray(t, num, den, zin);
    *sb = ug_scalar_on_ray(t, num, den, zout);
    return 1;
}

#endif
