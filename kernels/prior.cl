/* The prior's change when voxel v goes from its density to x, on the device:
 * fit::prior::local_change line for line (src/fit/prior.rs; tests/prior.rs checks the
 * two agree). PRIOR: 0 none, 1 smooth, 2 tv (exact), 3 mass (fit::prior::opencl_code);
 * PRIOR_W its weight λ; KH the optical depth per unit density across a voxel. */

inline real prior_delta(global const float *rho, int v, real x) {
    if (PRIOR == 0 || (real)PRIOR_W == 0) return 0;
    const real kh = (real)KH, x0 = (real)rho[v];
    if (PRIOR == 3) return (real)PRIOR_W * kh * (x - x0);
    const int px = v % NX, py = (v / NX) % NY, pz = v / (NX * NY);
    const int nb[6] = {px > 0 ? v - 1 : -1, px + 1 < NX ? v + 1 : -1,
                       py > 0 ? v - NX : -1, py + 1 < NY ? v + NX : -1,
                       pz > 0 ? v - NX * NY : -1, pz + 1 < NZ ? v + NX * NY : -1};
    real sum = 0;
    for (int i = 0; i < 6; ++i) {
        if (nb[i] < 0) continue;
        const real r = (real)rho[nb[i]];
        sum += PRIOR == 1 ? kh * kh * (x - x0) * (x + x0 - 2 * r) : kh * (fabs(x - r) - fabs(x0 - r));
    }
    return (real)PRIOR_W * sum;
}

/* prior_delta at (voxels[i], xs[i]) for i < len: the device's prior, read back by
 * OpenClBackend::prior_probe. */
kernel void prior_probe(global const float *rho, global const uint *voxels, global const real *xs,
                        global real *out, const int len) {
    const int i = get_global_id(0);
    if (i >= len) return;
    out[i] = prior_delta(rho, (int)voxels[i], xs[i]);
}
