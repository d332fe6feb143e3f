/* Per-voxel scattered source toward the observer, for unit luminosity (MODEL.md,
 * "Single scattering"): src = albedo * sum_k w_k P(cos t_k) exp(-tau_k) / (4 pi r_k^2),
 * so that J = (1 - exp(-sigma_t l)) * src. Mirrored by `source` in src/render/cpu.rs.
 *   rho:   density [z][y][x]
 *   stars: NSTARS x (x, y, z, luminosity / brightest), grid units
 *   cam:   observer direction in cam[0..3]
 */

/* Optical depth / KH from s to s + d (t in [0, 1]), exact for voxel-constant rho. */
inline real column_to(global const float *rho, real3 s, real3 d) {
    real lo = 0, hi = 1;
    if (!clip_to_box(s, d, &lo, &hi)) return 0;
    Walk w = walk_new(s, d, lo, hi);
    real sum = 0, dt;
    int idx;
    while (walk_next(&w, &idx, &dt)) sum += (real)rho[idx] * dt;
    return sum * length(d);
}

kernel void illuminate(global const float *rho, global const real *stars,
                       global const real *cam, global real *src) {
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
        real tau = 0;
#if EXTINCTION
        if (r2 > 0) tau = (real)KH * column_to(rho, s, d);
#endif
#if ISOTROPIC
        const real p = 1 / FOUR_PI;
#else
        const real p = r2 > 0 ? hg_phase(d / sqrt(r2), w_out) : 1 / FOUR_PI;
#endif
        acc += stars[4 * k + 3] * p * exp(-tau) / (FOUR_PI * fmax(r2, MIN_R2));
    }
    src[gid] = (real)ALBEDO * acc;
}
