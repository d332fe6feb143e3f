/* The optimizer's per-voxel line search on the device (src/optimize.rs is the
 * reference, line for line). One work-item per voxel of a run of voxels whose pixel
 * footprints are disjoint, so every work-item reads and writes its own part of the
 * state and the run's result equals visiting its voxels in order.
 * State per voxel u (n = NX = NY = NZ): rho, tau_ext (optical depth from the star
 * outside u), j (emission toward the observer), t (transmission to the observer);
 * per pixel: image. Geometry: g (source before extinction), l_self, and the shadow
 * CSR (start, shadow_u, shadow_l), grouped by pixel. */

#define NXY (NX * NY)
#define GOLD ((real)1.618033988749895)

typedef struct {
    global float *rho;
    global real *tau_ext, *j, *t, *image;
    global const real *target, *weight, *g;
    global const float *l_self;
    global const ulong *start;
    global const uint *shadow_u;
    global const float *shadow_l;
} OptState;

inline real emission(const OptState *s, int u, float rho) {
    const real kr = (real)KH * (real)rho;
    return s->g[u] * exp(-s->tau_ext[u] - kr * (real)s->l_self[u]) * -expm1(-kr);
}

inline real behind_sum(const OptState *s, int v) {
    const int pv = v % NXY, zv = v / NXY;
    real sum = 0;
    for (int z = 0; z < zv; ++z) sum += s->t[z * NXY + pv] * s->j[z * NXY + pv];
    for (ulong k = s->start[v]; k < s->start[v + 1]; ++k) {
        const int u = (int)s->shadow_u[k];
        if (u % NXY == pv && u / NXY < zv) sum -= s->t[u] * s->j[u];
    }
    return sum;
}

inline real delta_err(const OptState *s, int v, float rho_new, real behind) {
    const int pv = v % NXY, zv = v / NXY;
    const real d = (real)KH * ((real)rho_new - (real)s->rho[v]);
    const real absorb_behind = exp(-d);
    real derr = 0, own = 0, di = 0;
    int cur = -1;
    for (ulong k = s->start[v]; k < s->start[v + 1]; ++k) {
        const int u = (int)s->shadow_u[k];
        const int p = u % NXY;
        const real f = exp(-d * (real)s->shadow_l[k]);
        if (p == pv) {
            const real bf = u / NXY < zv ? absorb_behind : (real)1;
            own += s->t[u] * s->j[u] * (f * bf - 1);
            continue;
        }
        if (p != cur) {
            if (cur >= 0 && s->weight[cur] > 0) {
                const real r = s->image[cur] - s->target[cur];
                derr += s->weight[cur] * ((r + di) * (r + di) - r * r);
            }
            cur = p;
            di = 0;
        }
        di += s->t[u] * s->j[u] * (f - 1);
    }
    if (cur >= 0 && s->weight[cur] > 0) {
        const real r = s->image[cur] - s->target[cur];
        derr += s->weight[cur] * ((r + di) * (r + di) - r * r);
    }
    if (s->weight[pv] > 0) {
        const real j_new = emission(s, v, rho_new);
        const real di_own = own + s->t[v] * (j_new - s->j[v]) + behind * (absorb_behind - 1);
        const real r = s->image[pv] - s->target[pv];
        derr += s->weight[pv] * ((r + di_own) * (r + di_own) - r * r);
    }
    return derr;
}

inline void column(const OptState *s, int p) {
    real trans = 1, sum = 0;
    for (int z = NZ - 1; z >= 0; --z) {
        const int u = z * NXY + p;
        s->t[u] = trans;
        sum += trans * s->j[u];
        trans *= exp(-(real)KH * (real)s->rho[u]);
    }
    s->image[p] = sum;
}

inline void accept(const OptState *s, int v, float rho_new) {
    const int pv = v % NXY;
    const real d = (real)KH * ((real)rho_new - (real)s->rho[v]);
    for (ulong k = s->start[v]; k < s->start[v + 1]; ++k) {
        const int u = (int)s->shadow_u[k];
        const int p = u % NXY;
        s->tau_ext[u] += d * (real)s->shadow_l[k];
        const real j_new = emission(s, u, s->rho[u]);
        if (p != pv) s->image[p] += s->t[u] * (j_new - s->j[u]);
        s->j[u] = j_new;
    }
    s->rho[v] = rho_new;
    s->j[v] = emission(s, v, rho_new);
    column(s, pv);
}

/* RHO_MAX the ceiling; TIE the chi² within which the lower density wins; the prior's
 * change prior_delta is in prior.cl. */

#define F(x) (evals++, delta_err(s, v, (float)(x), behind) + prior_delta(s->rho, v, (real)(float)(x)))
#define CONSIDER(x, fx) if ((fx) < best_f) { best_x = (x); best_f = (fx); }

/* Bracketing, then Brent's method (Numerical Recipes) on [0, RHO_MAX], then the rule
 * against unseen dust, as optimize::minimize and Optimizer::line_search. Returns Δ;
 * *kept_lower says whether the rule chose the lower density. */
inline real line_search(const OptState *s, int v, real rho_step, real line_tol, float *out_x, uint *out_evals, int *kept_lower) {
    const real behind = behind_sum(s, v);
    const real x_max = (real)RHO_MAX;
    uint evals = 0;
    const real x0 = fmin((real)s->rho[v], x_max);
    const real step = fmax((real)0.5 * x0, rho_step);
    real best_x = x0, best_f = 0;
    const real up = fmin(x0 + step, x_max);
    const real fup = up > x0 ? F(up) : (real)0;
    CONSIDER(up, fup);
    real a, b, c, fb;
    if (fup < 0) {
        a = x0; b = up; fb = fup;
        c = b;
        for (int k = 0;;) {
            const real next = fmin(b + GOLD * (b - a), x_max);
            if (next == b) break;
            c = next;
            const real fc = F(c);
            CONSIDER(c, fc);
            ++k;
            if (fc > fb || k > 60) break;
            a = b; b = c; fb = fc;
        }
    } else {
        const real down = fmax(x0 - step, (real)0);
        if (down == x0) {
            a = 0; b = 0; c = up; fb = 0;
        } else {
            const real fdown = F(down);
            CONSIDER(down, fdown);
            if (fdown >= 0) {
                a = down; b = x0; c = up; fb = 0;
            } else {
                a = x0; b = down; fb = fdown;
                c = b;
                for (int k = 0;;) {
                    const real next = fmax(b - GOLD * (a - b), (real)0);
                    if (next == b) break;
                    c = next;
                    const real fc = F(c);
                    CONSIDER(c, fc);
                    ++k;
                    if (fc > fb || k > 60) break;
                    a = b; b = c; fb = fc;
                }
            }
        }
    }
    real lo = fmin(a, c), hi = fmax(a, c);
    real x = b, fx = fb, w = x, fw = fx, vv = x, fv = fx, d = 0, e = 0;
    for (int it = 0; it < 30; ++it) {
        const real xm = (real)0.5 * (lo + hi);
        const real tol1 = line_tol * fabs(x) + (real)1e-3 * rho_step;
        const real tol2 = 2 * tol1;
        if (fabs(x - xm) <= tol2 - (real)0.5 * (hi - lo)) break;
        bool golden = true;
        if (fabs(e) > tol1) {
            const real r = (x - w) * (fx - fv);
            real q = (x - vv) * (fx - fw);
            real p = (x - vv) * q - (x - w) * r;
            q = 2 * (q - r);
            if (q > 0) p = -p;
            q = fabs(q);
            const real etemp = e;
            e = d;
            if (!(fabs(p) >= fabs((real)0.5 * q * etemp) || p <= q * (lo - x) || p >= q * (hi - x))) {
                d = p / q;
                const real u = x + d;
                if (u - lo < tol2 || hi - u < tol2) d = copysign(tol1, xm - x);
                golden = false;
            }
        }
        if (golden) {
            e = x >= xm ? lo - x : hi - x;
            d = (1 - 1 / GOLD) * e;
        }
        real u = fabs(d) >= tol1 ? x + d : x + copysign(tol1, d);
        u = clamp(u, (real)0, x_max);
        const real fu = F(u);
        CONSIDER(u, fu);
        if (fu <= fx) {
            if (u >= x) lo = x; else hi = x;
            vv = w; fv = fw; w = x; fw = fx; x = u; fx = fu;
        } else {
            if (u < x) lo = u; else hi = u;
            if (fu <= fw || w == x) { vv = w; fv = fw; w = u; fw = fu; }
            else if (fu <= fv || vv == x || vv == w) { vv = u; fv = fu; }
        }
    }
    const real f0 = x0 > 0 ? F(0) : (real)0;
    *out_evals = evals;
    *kept_lower = 0;
    if (f0 < best_f) { *out_x = 0; return f0; }
    if (best_x > 0 && f0 <= best_f + (real)TIE) { *kept_lower = 1; *out_x = 0; return f0; }
    if (x0 < best_x && best_f >= -(real)TIE) { *kept_lower = 1; *out_x = (float)x0; return 0; }
    *out_x = (float)best_x;
    return best_f;
}

kernel void optimize_run(global float *rho, global real *tau_ext, global real *j, global real *t,
                         global real *image, global const real *target, global const real *weight,
                         global const real *g, global const float *l_self, global const ulong *start,
                         global const uint *shadow_u, global const float *shadow_l,
                         global const uint *order, const int run_start, const int run_len,
                         const real rho_step, const real line_tol, global uint *evals_out) {
    const int gid = get_global_id(0);
    if (gid >= run_len) return;
    OptState s = {rho, tau_ext, j, t, image, target, weight, g, l_self, start, shadow_u, shadow_l};
    const int v = (int)order[run_start + gid];
    float x;
    uint evals;
    int kept_lower;
    const real df = line_search(&s, v, rho_step, line_tol, &x, &evals, &kept_lower);
    if (x != rho[v] && (df < 0 || (kept_lower && x < rho[v]))) accept(&s, v, x);
    evals_out[run_start + gid] = evals;
}
