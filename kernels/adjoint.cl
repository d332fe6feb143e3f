/* The front view of an NX x NY x NZ cube and its exact adjoint, on the device: the
 * twin of FrontModel in src/render/adjoint.rs (read its module comment for the three
 * terms). Built with illuminate.cl and DENSITY_REAL=1: x, the voxels' optical depths,
 * is read where the renderer reads rho (KH = 1, EXTINCTION = 1).
 *   x:       per voxel optical depth [z][y][x]
 *   stars:   NSTARS x (x, y, z, unused), grid units; cells: as for tau_sweep
 *   source0: NSTARS x NN unattenuated source per voxel, scaled by the host
 *   lit:     NSTARS x NN, S_k exp(-tau_k); adjoint_columns overwrites it with
 *            lambda_k = dE/dtau_k (the forward is recomputed on every call)
 *   t:       transmission from each voxel's front face to the observer
 *
 * The transposed illumination scatters: a voxel's lambda goes to every voxel its ray
 * from the star crosses, and in the fast sweep to its four upwind centres, so many
 * work items add to one place. Float atomics would make the sum depend on the order
 * the device runs them in, and the gradient must be bit-identical run to run
 * (checkpoints resume bit for bit). A gather (each voxel finds the rays that cross
 * it) has no regular inverse for the sweep's stencils. So every scattered term is
 * added as a 64-bit fixed-point integer (atom_add, cl_khr_int64_base_atomics):
 * integer sums do not depend on order. The host picks the binary point E from the
 * data (fixed_point_exponent in opencl.rs): sum_v |lambda_v| = sum_p |G_p| I_p
 * exactly, the sweep's weights are non-negative and sum to 1, and each unit of lambda
 * deposits at most 2 KH (NX + NY + NZ) on its way to the star (a segment is at most
 * sqrt(3) times the planes it steps back), so no sum leaves the 63 bits, and one
 * rounding is 2^-E, about 1e-19 of the largest possible sum. */

#pragma OPENCL EXTENSION cl_khr_int64_base_atomics : enable

#define NN (NX * NY * NZ)

/* E enters as the powers of two 2^E and 2^-E (exact products; rint and a cast are
 * single instructions where ldexp and convert_long_rte are library calls that kept
 * PoCL's backward sweep at twice the forward's time). */
inline real from_fixed(long q, real unscale) { return (real)q * unscale; }

inline void add_fixed(global long *acc, int i, real v, real scale) {
    const long q = (long)rint(v * scale);
    if (q != 0) atom_add((volatile global long *)(acc + i), q);
}

/* S_k exp(-tau_k) for star k: tau_k from the sweep (FAST_ILLUMINATION, tau_exact and
 * tau_sweep run first) or traversed here. */
kernel void adjoint_lit(global const real *x, global const real *stars,
                        global const real *source0, global const real *tau_all,
                        const int k, global real *lit) {
    const int gid = get_global_id(0);
    if (gid >= NN) return;
    real tau;
#if FAST_ILLUMINATION
    tau = tau_all[k * NN + gid];
#else
    const int ix = gid % NX, iy = (gid / NX) % NY, iz = gid / (NX * NY);
    const real3 s = (real3)(stars[4 * k], stars[4 * k + 1], stars[4 * k + 2]);
    const real3 d = (real3)((real)ix + (real)0.5, (real)iy + (real)0.5, (real)iz + (real)0.5) - s;
    tau = dot(d, d) > 0 ? (real)KH * column_to(x, s, d) : 0;
#endif
    lit[k * NN + gid] = source0[k * NN + gid] * exp(-tau);
}

/* One pixel's column, front (z = NZ - 1) to back: the image and T per voxel. */
kernel void adjoint_front(global const real *x, global const real *lit, global real *t,
                          global real *image) {
    const int px = get_global_id(0), py = get_global_id(1);
    if (px >= NX || py >= NY) return;
    const int p = py * NX + px;
    real trans = 1, sum = 0;
    for (int z = NZ - 1; z >= 0; --z) {
        const int v = z * NX * NY + p;
        real l = 0;
        for (int k = 0; k < NSTARS; ++k) l += lit[k * NN + v];
        t[v] = trans;
        sum += trans * -expm1(-x[v]) * l;
        trans *= exp(-x[v]);
    }
    image[p] = sum;
}

/* The per-column terms for G = dE/dI: emission and the way out in `direct`, and
 * lambda_k in place of lit, back to front (the sum of T J behind each voxel). */
kernel void adjoint_columns(global const real *x, global const real *dimage,
                            global const real *t, global real *lit, global real *direct) {
    const int px = get_global_id(0), py = get_global_id(1);
    if (px >= NX || py >= NY) return;
    const int p = py * NX + px;
    const real g = dimage[p];
    real behind = 0;
    for (int z = 0; z < NZ; ++z) {
        const int v = z * NX * NY + p;
        const real a = -expm1(-x[v]);
        real l = 0;
        for (int k = 0; k < NSTARS; ++k) l += lit[k * NN + v];
        const real tv = t[v];
        direct[v] = g * (tv * exp(-x[v]) * l - behind);
        for (int k = 0; k < NSTARS; ++k) lit[k * NN + v] = -g * tv * a * lit[k * NN + v];
        behind += tv * a * l;
    }
}

#if FAST_ILLUMINATION
/* The sweep backwards, one shell at a time from the last: every voxel of a shell has
 * received all its downwind lambda (up, from later shells) and hands its total to
 * its stencil's upwind centres (earlier shells or exact voxels: no work item of the
 * shell reads what another adds) and to the voxels its segment crosses (grad).
 * Global size and voxels per work item as tau_sweep. */
kernel void adjoint_sweep(global const real *stars, global const int *cells, const int k,
                          const int shell, global const real *lambda_all,
                          global long *up, global long *grad, const real scale,
                          const real unscale) {
    const int x = get_global_id(0), y = get_global_id(1);
    if (x >= NX || y >= NY) return;
    global const int *cell = cells + 4 * k;
    global const real *lambda = lambda_all + k * NN;
    const int dx = x > cell[0] ? x - cell[0] : cell[0] - x;
    const int dy = y > cell[1] ? y - cell[1] : cell[1] - y;
    const int rem = shell - dx - dy;
    if (dx == 0 || dy == 0 || rem < 1) return;
    const real3 s = (real3)(stars[4 * k], stars[4 * k + 1], stars[4 * k + 2]);
    for (int j = 0; j < 2; ++j) {
        const int z = j == 0 ? cell[2] + rem : cell[2] - rem;
        if (z < 0 || z >= NZ || exact_cell(x, y, z, cell)) continue;
        const int idx = (z * NY + y) * NX + x;
        const real l = lambda[idx] + from_fixed(up[idx], unscale);
        if (l == 0) continue;
        int i0, i1, i2, i3;
        real u, v;
        const real3 seg = sweep_stencil(s, x, y, z, cell, &i0, &i1, &i2, &i3, &u, &v);
        add_fixed(up, i0, (1 - u) * (1 - v) * l, scale);
        add_fixed(up, i1, u * (1 - v) * l, scale);
        add_fixed(up, i2, (1 - u) * v * l, scale);
        add_fixed(up, i3, u * v * l, scale);
        const real3 c = (real3)((real)x + (real)0.5, (real)y + (real)0.5, (real)z + (real)0.5);
        const real w = (real)KH * l * length(seg);
        Walk walk = walk_new(c - seg, seg, 0, 1);
        real dt;
        int cell_idx;
        while (walk_next(&walk, &cell_idx, &dt))
            if (dt > 0) add_fixed(grad, cell_idx, w * dt, scale);
    }
}
#endif

/* The exact traversals transposed: each voxel's lambda (with, in the fast mode, what
 * the sweep handed it; swept voxels have spent theirs) along its ray from the star. */
kernel void adjoint_exact(global const real *stars, global const int *cells, const int k,
                          global const real *lambda_all, global const long *up,
                          global long *grad, const real scale, const real unscale) {
    const int gid = get_global_id(0);
    if (gid >= NN) return;
    const int ix = gid % NX, iy = (gid / NX) % NY, iz = gid / (NX * NY);
#if FAST_ILLUMINATION
    if (!exact_cell(ix, iy, iz, cells + 4 * k)) return;
    const real l = lambda_all[k * NN + gid] + from_fixed(up[gid], unscale);
#else
    const real l = lambda_all[k * NN + gid];
#endif
    if (l == 0) return;
    const real3 s = (real3)(stars[4 * k], stars[4 * k + 1], stars[4 * k + 2]);
    const real3 d = (real3)((real)ix + (real)0.5, (real)iy + (real)0.5, (real)iz + (real)0.5) - s;
    if (dot(d, d) == 0) return;
    real lo = 0, hi = 1;
    if (!clip_to_box(s, d, &lo, &hi)) return;
    const real w = (real)KH * l * length(d);
    Walk walk = walk_new(s, d, lo, hi);
    real dt;
    int idx;
    while (walk_next(&walk, &idx, &dt))
        if (dt > 0) add_fixed(grad, idx, w * dt, scale);
}
