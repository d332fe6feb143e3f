//! Statistics and filters on frames: sigma clipping, SExtractor's mode, box and
//! Gaussian smoothing, robust sigma, annulus medians, small linear solves, connected
//! components and discs.

/// Sigma-clipped statistics (3 sigma, to convergence): (mean, median, std).
pub fn clipped_stats(values: &mut Vec<f32>) -> Option<(f64, f64, f64)> {
    values.retain(|v| v.is_finite());
    if values.is_empty() {
        return None;
    }
    let mut lo = f32::NEG_INFINITY;
    let mut hi = f32::INFINITY;
    let mut stats = (0.0, 0.0, 0.0);
    for _ in 0..20 {
        let mut kept: Vec<f32> = values
            .iter()
            .copied()
            .filter(|v| *v >= lo && *v <= hi)
            .collect();
        if kept.is_empty() {
            break;
        }
        let n = kept.len() as f64;
        let mean = kept.iter().map(|&v| v as f64).sum::<f64>() / n;
        let var = kept.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n.max(2.0);
        let std = var.sqrt();
        let median = binned_median(&mut kept, 0.02 * std);
        let (nlo, nhi) = ((median - 3.0 * std) as f32, (median + 3.0 * std) as f32);
        stats = (mean, median, std);
        if nlo == lo && nhi == hi {
            break;
        }
        lo = nlo;
        hi = nhi;
    }
    Some(stats)
}

/// The median of `v` (reordered), read between quantisation levels: where the
/// middle value is shared by several (integer or BSCALE-stepped data), the median
/// is interpolated inside that level's bin, q wide (the step to the nearest other
/// level), from the shares below and within it on a Gaussian's probit scale (linear
/// where the bin is at an end). Without ties it is the plain middle value; with
/// ties it no longer sticks to the level, whose step may be the noise or more
/// (SExtractor's mode, 2.5 median - 1.5 mean, would then lock on it). Steps below
/// `min_step` are left alone.
pub fn binned_median(v: &mut [f32], min_step: f64) -> f64 {
    let n = v.len();
    if n == 0 {
        return f64::NAN;
    }
    let mid = n / 2;
    let m = *v.select_nth_unstable_by(mid, f32::total_cmp).1;
    let (mut lo, mut eq) = (0usize, 0usize);
    let (mut below, mut above) = (f32::NEG_INFINITY, f32::INFINITY);
    for &x in v.iter() {
        if x < m {
            lo += 1;
            below = below.max(x);
        } else if x == m {
            eq += 1;
        } else {
            above = above.min(x);
        }
    }
    if eq < 2 {
        return m as f64;
    }
    let q = (m as f64 - below as f64).min(above as f64 - m as f64);
    // Steps far below the spread (float data's rounding) change nothing worth it.
    if !(q.is_finite() && q > 0.0 && q >= min_step) {
        return m as f64;
    }
    let (f_lo, f_hi) = (lo as f64 / n as f64, (lo + eq) as f64 / n as f64);
    let t = if f_lo > 0.0 && f_hi < 1.0 {
        let (a, b) = (normal_quantile(f_lo), normal_quantile(f_hi));
        -a / (b - a)
    } else {
        (0.5 - f_lo) / (f_hi - f_lo)
    };
    m as f64 - 0.5 * q + q * t.clamp(0.0, 1.0)
}

/// The standard normal quantile (Acklam's rational approximation, relative error
/// below 1.2e-9), for p in (0, 1).
pub fn normal_quantile(p: f64) -> f64 {
    const A: [f64; 6] = [
        -3.969683028665376e1,
        2.209460984245205e2,
        -2.759285104469687e2,
        1.383_577_518_672_69e2,
        -3.066479806614716e1,
        2.506628277459239,
    ];
    const B: [f64; 5] = [
        -5.447609879822406e1,
        1.615858368580409e2,
        -1.556989798598866e2,
        6.680131188771972e1,
        -1.328068155288572e1,
    ];
    const C: [f64; 6] = [
        -7.784894002430293e-3,
        -3.223964580411365e-1,
        -2.400758277161838,
        -2.549732539343734,
        4.374664141464968,
        2.938163982698783,
    ];
    const D: [f64; 4] = [
        7.784695709041462e-3,
        3.224671290700398e-1,
        2.445134137142996,
        3.754408661907416,
    ];
    let p = p.clamp(1e-300, 1.0 - 1e-16);
    let tail = |q: f64| {
        (((((C[0] * q + C[1]) * q + C[2]) * q + C[3]) * q + C[4]) * q + C[5])
            / ((((D[0] * q + D[1]) * q + D[2]) * q + D[3]) * q + 1.0)
    };
    if p < 0.02425 {
        tail((-2.0 * p.ln()).sqrt())
    } else if p > 1.0 - 0.02425 {
        -tail((-2.0 * (1.0 - p).ln()).sqrt())
    } else {
        let q = p - 0.5;
        let r = q * q;
        (((((A[0] * r + A[1]) * r + A[2]) * r + A[3]) * r + A[4]) * r + A[5]) * q
            / (((((B[0] * r + B[1]) * r + B[2]) * r + B[3]) * r + B[4]) * r + 1.0)
    }
}

/// SExtractor's estimate of the mode of a clipped distribution.
pub fn mode(mean: f64, median: f64, std: f64) -> f64 {
    if std > 0.0 && (mean - median).abs() / std < 0.3 {
        2.5 * median - 1.5 * mean
    } else {
        median
    }
}

/// Box mean over (2r+1)² pixels of the finite values (NaN where none), via an
/// integral image so the cost does not depend on r.
pub fn box_mean(data: &[f32], w: usize, h: usize, r: usize) -> Vec<f32> {
    let mut sum = vec![0f64; (w + 1) * (h + 1)];
    let mut cnt = vec![0u32; (w + 1) * (h + 1)];
    for y in 0..h {
        let (mut rs, mut rc) = (0f64, 0u32);
        for x in 0..w {
            let v = data[y * w + x];
            if v.is_finite() {
                rs += v as f64;
                rc += 1;
            }
            let i = (y + 1) * (w + 1) + x + 1;
            sum[i] = sum[i - (w + 1)] + rs;
            cnt[i] = cnt[i - (w + 1)] + rc;
        }
    }
    let mut out = vec![f32::NAN; w * h];
    for y in 0..h {
        let (y0, y1) = (y.saturating_sub(r), (y + r + 1).min(h));
        for x in 0..w {
            let (x0, x1) = (x.saturating_sub(r), (x + r + 1).min(w));
            let at = |yy: usize, xx: usize| yy * (w + 1) + xx;
            let s = sum[at(y1, x1)] - sum[at(y0, x1)] - sum[at(y1, x0)] + sum[at(y0, x0)];
            let c = cnt[at(y1, x1)] as i64 - cnt[at(y0, x1)] as i64 - cnt[at(y1, x0)] as i64
                + cnt[at(y0, x0)] as i64;
            if c > 0 {
                out[y * w + x] = (s / c as f64) as f32;
            }
        }
    }
    out
}

/// Separable Gaussian smoothing of the finite values (NaN treated as missing, the
/// kernel renormalised over what is present).
pub fn gaussian(data: &[f32], w: usize, h: usize, sigma: f64) -> Vec<f32> {
    let r = (3.0 * sigma).ceil().max(1.0) as isize;
    let k: Vec<f64> = (-r..=r)
        .map(|i| (-(i * i) as f64 / (2.0 * sigma * sigma)).exp())
        .collect();
    let pass = |src: &[f32], horizontal: bool| -> Vec<f32> {
        let mut out = vec![f32::NAN; w * h];
        for y in 0..h {
            for x in 0..w {
                let (mut s, mut ws) = (0.0, 0.0);
                // Away from the edges every tap is inside (the same sums, unchecked).
                let (c, n, step) = if horizontal { (x, w, 1) } else { (y, h, w) };
                if c as isize >= r && c as isize + r < n as isize {
                    let first = y * w + x - r as usize * step;
                    for (j, kv) in k.iter().enumerate() {
                        let v = src[first + j * step];
                        if v.is_finite() {
                            s += kv * v as f64;
                            ws += kv;
                        }
                    }
                    if ws > 0.0 {
                        out[y * w + x] = (s / ws) as f32;
                    }
                    continue;
                }
                for (j, kv) in k.iter().enumerate() {
                    let d = j as isize - r;
                    let (xx, yy) = if horizontal {
                        (x as isize + d, y as isize)
                    } else {
                        (x as isize, y as isize + d)
                    };
                    if xx < 0 || yy < 0 || xx >= w as isize || yy >= h as isize {
                        continue;
                    }
                    let v = src[yy as usize * w + xx as usize];
                    if v.is_finite() {
                        s += kv * v as f64;
                        ws += kv;
                    }
                }
                if ws > 0.0 {
                    out[y * w + x] = (s / ws) as f32;
                }
            }
        }
        out
    };
    pass(&pass(data, true), false)
}

pub fn paint_disc(mask: &mut [u8], w: usize, h: usize, cx: f64, cy: f64, r: f64, bit: u8) {
    let (x0, x1) = (
        (cx - r).floor().max(0.0) as usize,
        ((cx + r).ceil() as usize).min(w.saturating_sub(1)),
    );
    let (y0, y1) = (
        (cy - r).floor().max(0.0) as usize,
        ((cy + r).ceil() as usize).min(h.saturating_sub(1)),
    );
    if cx + r < 0.0 || cy + r < 0.0 {
        return;
    }
    for y in y0..=y1 {
        for x in x0..=x1 {
            let (dx, dy) = (x as f64 - cx, y as f64 - cy);
            if dx * dx + dy * dy <= r * r {
                mask[y * w + x] |= bit;
            }
        }
    }
}

/// 8-connected components of `on`, as lists of pixel indices.
pub fn components(on: &[bool], w: usize, h: usize) -> Vec<Vec<usize>> {
    let mut seen = vec![false; on.len()];
    let mut out = vec![];
    for start in 0..on.len() {
        if !on[start] || seen[start] {
            continue;
        }
        let mut comp = vec![];
        let mut stack = vec![start];
        seen[start] = true;
        while let Some(i) = stack.pop() {
            comp.push(i);
            let (x, y) = ((i % w) as isize, (i / w) as isize);
            for dy in -1..=1 {
                for dx in -1..=1 {
                    let (nx, ny) = (x + dx, y + dy);
                    if nx < 0 || ny < 0 || nx >= w as isize || ny >= h as isize {
                        continue;
                    }
                    let j = ny as usize * w + nx as usize;
                    if on[j] && !seen[j] {
                        seen[j] = true;
                        stack.push(j);
                    }
                }
            }
        }
        out.push(comp);
    }
    out
}

pub fn solve3(a: [[f64; 3]; 3], b: [f64; 3]) -> Option<[f64; 3]> {
    let det = |m: [[f64; 3]; 3]| {
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    };
    let d = det(a);
    if d.abs() < 1e-300 {
        return None;
    }
    let mut out = [0.0; 3];
    for (k, o) in out.iter_mut().enumerate() {
        let mut m = a;
        for i in 0..3 {
            m[i][k] = b[i];
        }
        *o = det(m) / d;
    }
    Some(out)
}

/// Indices of the pixels of a `w × h` frame at distances r_in..r_out (inclusive) from
/// pixel (x, y), row by row (`each_in_annulus`'s walk).
pub fn annulus(
    w: usize,
    h: usize,
    x: usize,
    y: usize,
    r_in: f64,
    r_out: f64,
) -> impl Iterator<Item = usize> {
    let mut out = vec![];
    each_in_annulus(w, h, x, y, r_in, r_out, |i| out.push(i));
    out.into_iter()
}

/// Median of `v` (reordered), the mean of the middle two for an even count; NaN when empty.
pub fn median_f64(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n == 0 {
        f64::NAN
    } else if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// Medians of two images over the annulus r_in..r_out around (x, y).
#[allow(clippy::too_many_arguments)]
pub fn annulus_medians(
    a: &[f32],
    b: &[f32],
    w: usize,
    h: usize,
    x: usize,
    y: usize,
    r_in: f64,
    r_out: f64,
) -> (f64, f64) {
    let (mut va, mut vb) = (vec![], vec![]);
    each_in_annulus(w, h, x, y, r_in, r_out, |i| {
        if a[i].is_finite() && b[i].is_finite() {
            va.push(a[i]);
            vb.push(b[i]);
        }
    });
    (upper_median(&mut va), upper_median(&mut vb))
}

/// The element at `len / 2` in order (the upper median), 0 for none.
fn upper_median(v: &mut [f32]) -> f64 {
    if v.is_empty() {
        0.0
    } else {
        let m = v.len() / 2;
        *v.select_nth_unstable_by(m, f32::total_cmp).1 as f64
    }
}

/// The finite values of `a` in the annulus r_in..r_out around (x, y).
pub fn annulus_values(
    a: &[f32],
    w: usize,
    h: usize,
    (x, y): (usize, usize),
    r_in: f64,
    r_out: f64,
) -> Vec<f32> {
    let mut v = vec![];
    each_in_annulus(w, h, x, y, r_in, r_out, |i| {
        if a[i].is_finite() {
            v.push(a[i]);
        }
    });
    v
}

/// Calls `at` with each pixel of the annulus r_in..r_out around (x, y), row by row
/// (rows outside the frame skipped whole): the one walk behind `annulus` and the
/// annulus statistics.
pub(super) fn each_in_annulus(
    w: usize,
    h: usize,
    x: usize,
    y: usize,
    r_in: f64,
    r_out: f64,
    mut at: impl FnMut(usize),
) {
    let r = r_out.ceil() as isize;
    let (lo, hi) = (r_in * r_in, r_out * r_out);
    for dy in -r..=r {
        let yy = y as isize + dy;
        if !(0..h as isize).contains(&yy) {
            continue;
        }
        for dx in -r..=r {
            let d2 = (dx * dx + dy * dy) as f64;
            let xx = x as isize + dx;
            if (lo..=hi).contains(&d2) && (0..w as isize).contains(&xx) {
                at(yy as usize * w + xx as usize);
            }
        }
    }
}

/// The first of `annulus_medians` alone (of one image).
pub fn annulus_median(
    a: &[f32],
    w: usize,
    h: usize,
    x: usize,
    y: usize,
    r_in: f64,
    r_out: f64,
) -> f64 {
    upper_median(&mut annulus_values(a, w, h, (x, y), r_in, r_out))
}

/// Robust sigma from the median absolute deviation.
pub fn mad_sigma(values: &[f32]) -> f64 {
    let mut v: Vec<f32> = values.iter().copied().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return 0.0;
    }
    let mid = v.len() / 2;
    let med = *v.select_nth_unstable_by(mid, f32::total_cmp).1;
    let mut d: Vec<f32> = v.iter().map(|x| (x - med).abs()).collect();
    let md = *d.select_nth_unstable_by(mid, f32::total_cmp).1;
    1.4826 * md as f64
}

pub fn is_edge(on: &[bool], i: usize, w: usize, h: usize) -> bool {
    let (x, y) = (i % w, i / w);
    x == 0
        || y == 0
        || x + 1 == w
        || y + 1 == h
        || !on[i - 1]
        || !on[i + 1]
        || !on[i - w]
        || !on[i + w]
}

pub fn centroid(c: &[usize], w: usize) -> (f64, f64) {
    let n = c.len() as f64;
    let sx: f64 = c.iter().map(|&i| (i % w) as f64).sum();
    let sy: f64 = c.iter().map(|&i| (i / w) as f64).sum();
    (sx / n, sy / n)
}

/// Median of the finite values (None when there are none).
pub fn median(values: &[f32]) -> Option<f64> {
    let mut v: Vec<f32> = values.iter().copied().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return None;
    }
    let m = v.len() / 2;
    Some(*v.select_nth_unstable_by(m, f32::total_cmp).1 as f64)
}

/// Solves `a x = b` (n × n, row-major) by Gaussian elimination with partial pivoting;
/// None when the matrix is singular.
pub fn solve_linear(mut a: Vec<f64>, mut b: Vec<f64>) -> Option<Vec<f64>> {
    let n = b.len();
    debug_assert_eq!(a.len(), n * n);
    let scale = a.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    if !(scale > 0.0 && scale.is_finite()) {
        return None;
    }
    for c in 0..n {
        let p = (c..n).max_by(|&i, &j| a[i * n + c].abs().total_cmp(&a[j * n + c].abs()))?;
        if a[p * n + c].abs() <= 1e-14 * scale {
            return None;
        }
        if p != c {
            for k in 0..n {
                a.swap(p * n + k, c * n + k);
            }
            b.swap(p, c);
        }
        for r in c + 1..n {
            let f = a[r * n + c] / a[c * n + c];
            if f != 0.0 {
                for k in c..n {
                    a[r * n + k] -= f * a[c * n + k];
                }
                b[r] -= f * b[c];
            }
        }
    }
    let mut x = vec![0.0; n];
    for r in (0..n).rev() {
        let s: f64 = (r + 1..n).map(|k| a[r * n + k] * x[k]).sum();
        x[r] = (b[r] - s) / a[r * n + r];
    }
    x.iter().all(|v| v.is_finite()).then_some(x)
}

/// The diagonal of the inverse of `a` (n × n, row-major), by one Gauss–Jordan
/// elimination with partial pivoting; None when the matrix is singular (the test of
/// `solve_linear`).
pub fn inverse_diagonal(mut a: Vec<f64>, n: usize) -> Option<Vec<f64>> {
    debug_assert_eq!(a.len(), n * n);
    let scale = a.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    if !(scale > 0.0 && scale.is_finite()) {
        return None;
    }
    let mut inv = vec![0.0; n * n];
    for i in 0..n {
        inv[i * n + i] = 1.0;
    }
    for c in 0..n {
        let p = (c..n).max_by(|&i, &j| a[i * n + c].abs().total_cmp(&a[j * n + c].abs()))?;
        if a[p * n + c].abs() <= 1e-14 * scale {
            return None;
        }
        if p != c {
            for k in 0..n {
                a.swap(p * n + k, c * n + k);
                inv.swap(p * n + k, c * n + k);
            }
        }
        let d = a[c * n + c];
        for k in 0..n {
            a[c * n + k] /= d;
            inv[c * n + k] /= d;
        }
        for r in 0..n {
            if r == c {
                continue;
            }
            let f = a[r * n + c];
            if f != 0.0 {
                for k in 0..n {
                    a[r * n + k] -= f * a[c * n + k];
                    inv[r * n + k] -= f * inv[c * n + k];
                }
            }
        }
    }
    let d: Vec<f64> = (0..n).map(|i| inv[i * n + i]).collect();
    d.iter().all(|v| v.is_finite()).then_some(d)
}

/// Blank (non-finite) pixels with at least three finite neighbours get the mean of
/// those neighbours (two passes), so a blank on a star's peak neither hides the star
/// from detection nor leaves a hole in its fit's start; wider blank areas stay blank.
pub fn fill_blanks(data: &[f32], w: usize, h: usize) -> Vec<f32> {
    let mut out = data.to_vec();
    for _ in 0..2 {
        let src = out.clone();
        for y in 0..h {
            for x in 0..w {
                if src[y * w + x].is_finite() {
                    continue;
                }
                let (mut s, mut n) = (0.0f64, 0);
                for (dx, dy) in [
                    (-1, -1),
                    (0, -1),
                    (1, -1),
                    (-1, 0),
                    (1, 0),
                    (-1, 1),
                    (0, 1),
                    (1, 1),
                ] {
                    let (nx, ny) = (x as isize + dx, y as isize + dy);
                    if nx >= 0 && ny >= 0 && (nx as usize) < w && (ny as usize) < h {
                        let v = src[ny as usize * w + nx as usize];
                        if v.is_finite() {
                            s += v as f64;
                            n += 1;
                        }
                    }
                }
                if n >= 3 {
                    out[y * w + x] = (s / n as f64) as f32;
                }
            }
        }
    }
    out
}

/// The pixel noise around each pixel, at least `floor`: the robust sigma of the
/// differences of horizontally adjacent pixels (MAD / sqrt 2) in boxes of `b` pixels,
/// so a frame whose sky is almost noiseless but whose nebula is not (a processed
/// photograph) is judged by the noise where each star sits.
pub fn local_noise(data: &[f32], w: usize, h: usize, b: usize, floor: f64) -> Vec<f32> {
    let b = b.max(8);
    let (nx, ny) = (w.div_ceil(b), h.div_ceil(b));
    let mut boxes = vec![floor as f32; nx * ny];
    for by in 0..ny {
        for bx in 0..nx {
            let mut d = vec![];
            for y in by * b..((by + 1) * b).min(h) {
                for x in bx * b..((bx + 1) * b).min(w).saturating_sub(1) {
                    let (p, q) = (data[y * w + x], data[y * w + x + 1]);
                    if p.is_finite() && q.is_finite() {
                        d.push(p - q);
                    }
                }
            }
            if d.len() >= 16 {
                let s = mad_sigma(&d) / std::f64::consts::SQRT_2;
                boxes[by * nx + bx] = s.max(floor) as f32;
            }
        }
    }
    (0..w * h)
        .map(|i| boxes[((i / w) / b) * nx + (i % w) / b])
        .collect()
}

/// Pixels within `r` of any `on` pixel (a disc dilation).
pub fn dilate(on: &[bool], w: usize, h: usize, r: f64) -> Vec<bool> {
    let mut out = on.to_vec();
    let ri = r.floor() as isize;
    let offsets: Vec<(isize, isize)> = (-ri..=ri)
        .flat_map(|dy| (-ri..=ri).map(move |dx| (dx, dy)))
        .filter(|&(dx, dy)| ((dx * dx + dy * dy) as f64) <= r * r)
        .collect();
    for i in 0..on.len() {
        if !on[i] || !is_edge(on, i, w, h) {
            continue;
        }
        let (x, y) = ((i % w) as isize, (i / w) as isize);
        for &(dx, dy) in &offsets {
            let (nx, ny) = (x + dx, y + dy);
            if nx >= 0 && ny >= 0 && (nx as usize) < w && (ny as usize) < h {
                out[ny as usize * w + nx as usize] = true;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clipped_stats_ignore_outliers_and_nan() {
        // A deterministic, nearly normal sample: sums of 12 uniforms from an LCG.
        let mut s = 12345u64;
        let mut u = || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (s >> 11) as f64 / (1u64 << 53) as f64
        };
        let mut v: Vec<f32> = (0..20000)
            .map(|_| (10.0 + 2.0 * ((0..12).map(|_| u()).sum::<f64>() - 6.0)) as f32)
            .collect();
        v.extend([1e6f32; 200]);
        v.push(f32::NAN);
        let (mean, med, std) = clipped_stats(&mut v).unwrap();
        assert!(
            (mean - 10.0).abs() < 0.05 && (med - 10.0).abs() < 0.05,
            "{mean} {med}"
        );
        assert!((std / 2.0 - 1.0).abs() < 0.05, "{std}");
        assert!(clipped_stats(&mut vec![f32::NAN]).is_none());
    }

    #[test]
    fn the_median_of_quantised_values_does_not_stick_to_a_level() {
        assert!((normal_quantile(0.975) - 1.959964).abs() < 1e-5);
        assert!((normal_quantile(0.01) + 2.326348).abs() < 1e-5);
        // Gaussian noise of sigma 1 around 0.3, rounded to steps of 0.5, 1 and 3.
        let mut s = 777u64;
        let mut u = || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (s >> 11) as f64 / (1u64 << 53) as f64
        };
        let g: Vec<f64> = (0..40000)
            .map(|_| (-2.0 * u().max(1e-300).ln()).sqrt() * (std::f64::consts::TAU * u()).cos())
            .collect();
        for q in [0.5, 1.0, 3.0] {
            for mu in [0.0, 0.3, 0.5, 1.1] {
                let mut v: Vec<f32> = g
                    .iter()
                    .map(|x| ((x + mu) / q).round() as f32 * q as f32)
                    .collect();
                let m = binned_median(&mut v, 0.0);
                assert!((m - mu).abs() < 0.1, "step {q}, level {mu}: median {m}");
            }
        }
        let mut plain = vec![3.0f32, 1.0, 2.0];
        assert_eq!(binned_median(&mut plain, 0.0), 2.0);
    }

    #[test]
    fn linear_solves_agree_with_known_answers() {
        let a = [[4.0, 1.0, 2.0], [1.0, 3.0, 0.5], [2.0, 0.5, 5.0]];
        let x = [1.0, -2.0, 0.5];
        let b: Vec<f64> = (0..3)
            .map(|i| (0..3).map(|j| a[i][j] * x[j]).sum())
            .collect();
        let s3 = solve3(a, [b[0], b[1], b[2]]).unwrap();
        let sn = solve_linear(a.iter().flatten().copied().collect(), b.clone()).unwrap();
        for k in 0..3 {
            assert!((s3[k] - x[k]).abs() < 1e-12 && (sn[k] - x[k]).abs() < 1e-12);
        }
        assert!(
            solve3(
                [[1.0, 2.0, 3.0], [2.0, 4.0, 6.0], [0.0, 0.0, 1.0]],
                [1.0; 3]
            )
            .is_none()
        );
        assert!(solve_linear(vec![1.0, 2.0, 2.0, 4.0], vec![1.0, 1.0]).is_none());
        let d = inverse_diagonal(vec![4.0, 1.0, 1.0, 3.0], 2).unwrap();
        assert!((d[0] - 3.0 / 11.0).abs() < 1e-12 && (d[1] - 4.0 / 11.0).abs() < 1e-12);
        assert!(inverse_diagonal(vec![1.0, 2.0, 2.0, 4.0], 2).is_none());
        // Pivoting: a zero on the diagonal.
        assert_eq!(
            solve_linear(vec![0.0, 1.0, 1.0, 0.0], vec![2.0, 3.0]).unwrap(),
            vec![3.0, 2.0]
        );
    }

    #[test]
    fn dilation_and_components() {
        let (w, h) = (9, 9);
        let mut on = vec![false; w * h];
        on[4 * w + 4] = true;
        on[0] = true;
        assert_eq!(components(&on, w, h).len(), 2);
        let d = dilate(&on, w, h, 2.0);
        assert!(d[4 * w + 6] && d[6 * w + 4] && !d[6 * w + 6]);
        assert_eq!(median(&[3.0, f32::NAN, 1.0, 2.0]), Some(2.0));
    }
}
