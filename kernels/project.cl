/* Orthographic view: each pixel is the mean of OVERSAMPLE^2 parallel rays, each
 * summing T * (1 - exp(-sigma_t l)) * src over the exact segments it cuts, front to
 * back (MODEL.md, "Any other view"). Mirrored by `pixel` in src/render/cpu.rs.
 *   cam: observer direction [0..3], right [3..6], up [6..9], pixel edge [9],
 *        width [10], height [11]; image row 0 is the bottom row.
 */
kernel void project(global const float *rho, global const real *src,
                    global const real *cam, global float *image) {
    const int px = get_global_id(0), py = get_global_id(1);
    const int width = (int)cam[10], height = (int)cam[11];
    if (px >= width || py >= height) return;
    const real3 d = (real3)(cam[0], cam[1], cam[2]);
    const real3 r = (real3)(cam[3], cam[4], cam[5]);
    const real3 u = (real3)(cam[6], cam[7], cam[8]);
    const real pix = cam[9];
    const real3 centre = (real3)((real)NX, (real)NY, (real)NZ) / 2;
    const real3 dir = -d;
    real sum = 0;
    for (int b = 0; b < OVERSAMPLE; ++b) {
        for (int a = 0; a < OVERSAMPLE; ++a) {
            const real fu = (real)px + ((real)a + (real)0.5) / OVERSAMPLE - (real)width / 2;
            const real fv = (real)py + ((real)b + (real)0.5) / OVERSAMPLE - (real)height / 2;
            const real3 o = centre + r * (fu * pix) + u * (fv * pix);
            real lo = -INFINITY, hi = INFINITY;
            if (!clip_to_box(o, dir, &lo, &hi)) continue;
            Walk w = walk_new(o, dir, lo, hi);
            real intensity = 0, transmit = 1, dt;
            int idx;
            while (walk_next(&w, &idx, &dt)) {
                const real tau = (real)KH * (real)rho[idx] * dt;
                intensity += transmit * -expm1(-tau) * src[idx];
#if EXTINCTION
                transmit *= exp(-tau);
#endif
            }
            sum += intensity;
        }
    }
    image[py * width + px] = (float)(sum / (OVERSAMPLE * OVERSAMPLE));
}
