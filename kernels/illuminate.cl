/* Per-voxel scattered source toward the observer, for unit luminosity (MODEL.md,
 * "Single scattering"): src = albedo * sum_k w_k P(cos t_k) exp(-tau_k) / (4 pi r_k^2),
 * so that J = (1 - exp(-sigma_t l)) * src. Mirrored by `source` in src/render/cpu.rs.
 *   rho:   density [z][y][x]
 *   stars: NSTARS x (x, y, z, luminosity / brightest), grid units
 *   cam:   observer direction in cam[0..3]
 */

/* What the traversals read: the renderer's float32 density, or (DENSITY_REAL, set by
 * the adjoint's programs, kernels/adjoint.cl) optical depths in the kernels' own
 * precision, so the float64 gradient sees no float32 rounding of its variables. */
#if DENSITY_REAL
typedef real density_t;
#else
typedef float density_t;
#endif

/* Optical depth / KH from s to s + d (t in [0, 1]), exact for voxel-constant rho. */
inline real column_to(global const density_t *rho, real3 s, real3 d) {
    real lo = 0, hi = 1;
    if (!clip_to_box(s, d, &lo, &hi)) return 0;
    Walk w = walk_new(s, d, lo, hi);
    real sum = 0, dt;
    int idx;
    while (walk_next(&w, &idx, &dt)) sum += (real)rho[idx] * dt;
    return sum * length(d);
}

#if FAST_ILLUMINATION
/* Short characteristics (FAST_ILLUMINATION, Spec::fast): tau_star is swept outward
 * from the star. Mirrored by `tau_field`, `exact_cell` and `sweep_cell` in
 * src/render/cpu.rs.
 *   stars: as for illuminate; k: which star
 *   cells: per star its cell (x, y, z, unused), clamped to [-1, n], from the host
 *   tau:   NSTARS x NX*NY*NZ tau_star (KH included); star k's at tau + k*NX*NY*NZ */

/* Voxels traversed exactly: on a plane through the star's cell, within
 * FAST_EXACT_RADIUS of it, or with a neighbour toward the star outside the box.
 * Scalar code throughout: PoCL vectorises work items only without private arrays. */
#define EXACT_AXIS(I, C, N)                                              \
    {                                                                    \
        const int dd = (I) - (C);                                        \
        if (dd == 0) return true;                                        \
        const int j = (I) - (dd > 0 ? 1 : -1);                           \
        if (j < 0 || j >= (N)) return true;                              \
        cheb = max(cheb, dd > 0 ? dd : -dd);                             \
    }
inline bool exact_cell(int x, int y, int z, global const int *cell) {
    int cheb = 0;
    EXACT_AXIS(x, cell[0], NX)
    EXACT_AXIS(y, cell[1], NY)
    EXACT_AXIS(z, cell[2], NZ)
    return cheb <= FAST_EXACT_RADIUS;
}

kernel void tau_exact(global const density_t *rho, global const real *stars,
                      global const int *cells, const int k, global real *tau_all) {
    const int gid = get_global_id(0);
    if (gid >= NX * NY * NZ) return;
    global const real *star = stars + 4 * k;
    global const int *cell = cells + 4 * k;
    global real *tau = tau_all + k * NX * NY * NZ;
    const int x = gid % NX, y = (gid / NX) % NY, z = gid / (NX * NY);
    if (!exact_cell(x, y, z, cell)) return;
    const real3 s = (real3)(star[0], star[1], star[2]);
    const real3 d = (real3)((real)x + (real)0.5, (real)y + (real)0.5, (real)z + (real)0.5) - s;
    tau[gid] = dot(d, d) > 0 ? (real)KH * column_to(rho, s, d) : 0;
}

/* The centres between voxel index I and the star's cell C (or the box's face) on
 * one axis: [LO, HI]. */
#define SPAN(I, C, N, LO, HI)                                            \
    {                                                                    \
        const int end = (I) > (C) ? max((C), 0) : min((C), (N) - 1);     \
        LO = min(end, (I));                                              \
        HI = max(end, (I));                                              \
    }

/* Bracketing centres Q0, Q1 and weight W on a non-dominant axis for the upwind
 * point's coordinate P (grid units), kept in [LO, HI]. */
#define BRACKET(P, LO, HI, Q0, Q1, W)                                    \
    {                                                                    \
        const real q = clamp((P) - (real)0.5, (real)(LO), (real)(HI));   \
        Q0 = min((int)floor(q), (HI));                                   \
        Q1 = min(Q0 + 1, (HI));                                          \
        W = q - (real)Q0;                                                \
    }

/* The stencil of one fast-sweep voxel (see `stencil` in cpu.rs): the four centres
 * I0..I3 FAST_STEP planes (or fewer) back toward the star, with bilinear weights
 * (1-u)(1-v), u(1-v), (1-u)v, uv, and the segment from the upwind point c - seg to
 * the voxel's centre c (returned). The sweep and its transpose (adjoint.cl) share it. */
inline real3 sweep_stencil(real3 s, int x, int y, int z, global const int *cell,
                           int *i0, int *i1, int *i2, int *i3, real *u, real *v) {
    const real3 c = (real3)((real)x + (real)0.5, (real)y + (real)0.5, (real)z + (real)0.5);
    const real3 d = c - s;
    const real3 ad = fabs(d);
    int lx, hx, ly, hy, lz, hz;
    SPAN(x, cell[0], NX, lx, hx)
    SPAN(y, cell[1], NY, ly, hy)
    SPAN(z, cell[2], NZ, lz, hz)
    const int m = min(min(FAST_STEP, hx - lx), min(hy - ly, hz - lz));
    real f;
    if (ad.x >= ad.y && ad.x >= ad.z) {
        f = (real)m / ad.x;
        const int xn = d.x > 0 ? x - m : x + m;
        int y0, y1, z0, z1;
        BRACKET(c.y - d.y * f, ly, hy, y0, y1, *u)
        BRACKET(c.z - d.z * f, lz, hz, z0, z1, *v)
        *i0 = (z0 * NY + y0) * NX + xn; *i1 = (z0 * NY + y1) * NX + xn;
        *i2 = (z1 * NY + y0) * NX + xn; *i3 = (z1 * NY + y1) * NX + xn;
    } else if (ad.y >= ad.z) {
        f = (real)m / ad.y;
        const int yn = d.y > 0 ? y - m : y + m;
        int z0, z1, x0, x1;
        BRACKET(c.z - d.z * f, lz, hz, z0, z1, *u)
        BRACKET(c.x - d.x * f, lx, hx, x0, x1, *v)
        *i0 = (z0 * NY + yn) * NX + x0; *i1 = (z1 * NY + yn) * NX + x0;
        *i2 = (z0 * NY + yn) * NX + x1; *i3 = (z1 * NY + yn) * NX + x1;
    } else {
        f = (real)m / ad.z;
        const int zn = d.z > 0 ? z - m : z + m;
        int x0, x1, y0, y1;
        BRACKET(c.x - d.x * f, lx, hx, x0, x1, *u)
        BRACKET(c.y - d.y * f, ly, hy, y0, y1, *v)
        *i0 = (zn * NY + y0) * NX + x0; *i1 = (zn * NY + y0) * NX + x1;
        *i2 = (zn * NY + y1) * NX + x0; *i3 = (zn * NY + y1) * NX + x1;
    }
    return d * f;
}

/* tau_star of one voxel from its stencil: the upwind centres' tau_star, bilinear,
 * plus the exact segment from there (see sweep_cell in cpu.rs). */
inline real sweep_cell(global const density_t *rho, real3 s, int x, int y, int z,
                       global const int *cell, global const real *tau) {
    int i0, i1, i2, i3;
    real u, v;
    const real3 seg = sweep_stencil(s, x, y, z, cell, &i0, &i1, &i2, &i3, &u, &v);
    const real3 c = (real3)((real)x + (real)0.5, (real)y + (real)0.5, (real)z + (real)0.5);
    const real upwind = (1 - u) * (1 - v) * tau[i0] + u * (1 - v) * tau[i1]
                      + (1 - u) * v * tau[i2] + u * v * tau[i3];
    Walk w = walk_new(c - seg, seg, 0, 1);
    real sum = 0, dt;
    int idx;
    while (walk_next(&w, &idx, &dt)) sum += (real)rho[idx] * dt;
    return upwind + (real)KH * sum * length(seg);
}

/* One shell of the sweep: the voxels at |dx| + |dy| + |dz| == shell from the star's
 * cell that are not exact; their upwind centres lie on earlier shells or are exact.
 * Global size (NX, NY); each work item takes the (at most two) voxels of its column. */
kernel void tau_sweep(global const density_t *rho, global const real *stars,
                      global const int *cells, const int k, const int shell,
                      global real *tau_all) {
    const int x = get_global_id(0), y = get_global_id(1);
    if (x >= NX || y >= NY) return;
    global const real *star = stars + 4 * k;
    global const int *cell = cells + 4 * k;
    global real *tau = tau_all + k * NX * NY * NZ;
    const int dx = x > cell[0] ? x - cell[0] : cell[0] - x;
    const int dy = y > cell[1] ? y - cell[1] : cell[1] - y;
    const int rem = shell - dx - dy;
    if (dx == 0 || dy == 0 || rem < 1) return;
    const real3 s = (real3)(star[0], star[1], star[2]);
    for (int k = 0; k < 2; ++k) {
        const int z = k == 0 ? cell[2] + rem : cell[2] - rem;
        if (z < 0 || z >= NZ || exact_cell(x, y, z, cell)) continue;
        tau[(z * NY + y) * NX + x] = sweep_cell(rho, s, x, y, z, cell, tau);
    }
}
#endif

/* tau: NSTARS x NX*NY*NZ tau_star from the sweep (FAST_ILLUMINATION), else unused. */
kernel void illuminate(global const density_t *rho, global const real *stars,
                       global const real *cam, global const real *tau,
                       global real *src) {
    const int gid = get_global_id(0);
    if (gid >= NX * NY * NZ) return;
    const int x = gid % NX, y = (gid / NX) % NY, z = gid / (NX * NY);
    const real3 c = (real3)((real)x + (real)0.5, (real)y + (real)0.5, (real)z + (real)0.5);
    const real3 w_out = (real3)(cam[0], cam[1], cam[2]);
    real acc = 0;
    for (int k = 0; k < NSTARS; ++k) {
        const real3 s = (real3)(stars[4 * k], stars[4 * k + 1], stars[4 * k + 2]);
        const real3 d = c - s;
        const real r2 = dot(d, d);
        real tau_k = 0;
#if FAST_ILLUMINATION
        tau_k = tau[k * NX * NY * NZ + gid];
#elif EXTINCTION
        if (r2 > 0) tau_k = (real)KH * column_to(rho, s, d);
#endif
#if ISOTROPIC
        const real p = 1 / FOUR_PI;
#else
        const real p = r2 > 0 ? hg_phase(d / sqrt(r2), w_out) : 1 / FOUR_PI;
#endif
        acc += stars[4 * k + 3] * p * exp(-tau_k) / (FOUR_PI * fmax(r2, MIN_R2));
    }
    src[gid] = (real)ALBEDO * acc;
}
