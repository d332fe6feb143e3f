/* Shared definitions for the nebula3d kernels; see MODEL.md for the physics.
 * The host specialises every scene with build options (src/render/mod.rs, Spec):
 *   NX NY NZ     grid size          KH       kappa * voxel edge
 *   ALBEDO HG_G  dust               ISOTROPIC  g == 0: constant phase function
 *   NSTARS       number of stars    EXTINCTION 0 when no optical depth is visible
 *   USE_DOUBLE   float64 arithmetic OVERSAMPLE rays per pixel side
 * All geometry is in grid units: voxel i spans [i, i+1]. Mirrored in Rust by
 * src/render/grid.rs and src/render/cpu.rs. */

#if USE_DOUBLE
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
typedef double real;
typedef double3 real3;
#else
typedef float real;
typedef float3 real3;
#endif

#define FOUR_PI ((real)12.566370614359172)
/* r >= h/2: a star inside a voxel gives it a finite flux (MODEL.md). */
#define MIN_R2 ((real)0.25)

/* Henyey-Greenstein per steradian. 1 + g^2 - 2 g cos t is written as
 * (1 - g)^2 + 2 g (1 - cos t), which keeps float32 accurate for g near +-1. */
inline real hg_phase(real cos_t) {
    const real g = (real)HG_G;
    const real denom = fmax((1 - g) * (1 - g) + 2 * g * (1 - cos_t), (real)0);
    return (1 - g * g) / (FOUR_PI * denom * sqrt(denom));
}

/* Clips o + t dir to [0, n] on one axis; false when the ray misses that slab. */
inline bool clip_axis(real o, real d, real n, real *lo, real *hi) {
    if (d == 0) return o >= 0 && o <= n;
    const real ta = (0 - o) / d, tb = (n - o) / d;
    *lo = fmax(*lo, fmin(ta, tb));
    *hi = fmin(*hi, fmax(ta, tb));
    return true;
}

inline bool clip_to_box(real3 o, real3 d, real *lo, real *hi) {
    if (!clip_axis(o.x, d.x, (real)NX, lo, hi)) return false;
    if (!clip_axis(o.y, d.y, (real)NY, lo, hi)) return false;
    if (!clip_axis(o.z, d.z, (real)NZ, lo, hi)) return false;
    return *lo < *hi;
}

/* Amanatides-Woo traversal. Crossings are recomputed from the cell index at each
 * step (not accumulated), so rounding does not grow along the ray. */
typedef struct {
    real3 o, d;
    int cx, cy, cz;
    real t, t_end;
    int steps_left;
} Walk;

inline int start_cell(real p, real d, int n) {
    /* On a cell boundary the ray belongs to the cell it moves into. */
    const real c = d < 0 ? ceil(p) - 1 : floor(p);
    return clamp((int)c, 0, n - 1);
}

inline Walk walk_new(real3 o, real3 d, real t_start, real t_end) {
    Walk w;
    w.o = o;
    w.d = d;
    const real3 p = o + d * t_start;
    w.cx = start_cell(p.x, d.x, NX);
    w.cy = start_cell(p.y, d.y, NY);
    w.cz = start_cell(p.z, d.z, NZ);
    w.t = t_start;
    w.t_end = t_end;
    w.steps_left = NX + NY + NZ + 3;
    return w;
}

inline real next_crossing(real o, real d, int c) {
    if (d > 0) return ((real)(c + 1) - o) / d;
    if (d < 0) return ((real)c - o) / d;
    return INFINITY;
}

/* Yields the current cell's linear index and the t-length of the ray inside it. */
inline bool walk_next(Walk *w, int *idx, real *dt) {
    if (w->t >= w->t_end || w->steps_left <= 0) return false;
    w->steps_left--;
    const real tx = next_crossing(w->o.x, w->d.x, w->cx);
    const real ty = next_crossing(w->o.y, w->d.y, w->cy);
    const real tz = next_crossing(w->o.z, w->d.z, w->cz);
    int axis;
    real tn;
    if (tx <= ty && tx <= tz) { axis = 0; tn = tx; }
    else if (ty <= tz) { axis = 1; tn = ty; }
    else { axis = 2; tn = tz; }
    const real t_exit = fmax(fmin(tn, w->t_end), w->t);
    *idx = (w->cz * NY + w->cy) * NX + w->cx;
    *dt = t_exit - w->t;
    w->t = t_exit;
    if (t_exit < w->t_end) {
        if (axis == 0) {
            w->cx += w->d.x > 0 ? 1 : -1;
            if (w->cx < 0 || w->cx >= NX) w->t = w->t_end;
        } else if (axis == 1) {
            w->cy += w->d.y > 0 ? 1 : -1;
            if (w->cy < 0 || w->cy >= NY) w->t = w->t_end;
        } else {
            w->cz += w->d.z > 0 ? 1 : -1;
            if (w->cz < 0 || w->cz >= NZ) w->t = w->t_end;
        }
    }
    return true;
}
