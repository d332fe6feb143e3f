//! Synthetic nebulae for examples, tests and benchmarks: a clumpy, filamentary dust
//! cloud around the star with a cleared cavity, reproducible from a seed.

use crate::model::volume::Volume;
use anyhow::Result;

/// SplitMix64: tiny, fast and reproducible on every platform.
#[derive(Debug, Clone)]
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Self(seed ^ 0x9E37_79B9_7F4A_7C15)
    }

    /// The generator's whole state, to go on from later (`from_state`).
    pub fn state(&self) -> u64 {
        self.0
    }

    /// The generator where `state` left it.
    pub fn from_state(state: u64) -> Self {
        Self(state)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }

    /// Standard normal (Box–Muller).
    pub fn normal(&mut self) -> f64 {
        let u1 = self.uniform().max(1e-300);
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
}

/// A cloud of `nx × ny × nz` voxels in a box whose longest side is 1 length unit,
/// scaled so that with `kappa` the mean optical depth from the centre to the box
/// edge along the axes is about `tau`.
pub fn nebula(nx: usize, ny: usize, nz: usize, seed: u64, tau: f64, kappa: f64) -> Result<Volume> {
    let mut rng = Rng::new(seed);
    let n = nx.max(ny).max(nz) as f64;
    let h = 1.0 / n;
    // Blobs in units of the box half-size, centred near the star, some elongated.
    let blobs: Vec<[f64; 7]> = (0..24)
        .map(|_| {
            let r = rng.range(0.15, 0.75);
            let (th, ph) = (
                rng.range(0.0, std::f64::consts::PI),
                rng.range(0.0, std::f64::consts::TAU),
            );
            [
                r * th.sin() * ph.cos(),
                r * th.sin() * ph.sin(),
                r * th.cos(),
                rng.range(0.08, 0.3),
                rng.range(0.08, 0.3),
                rng.range(0.08, 0.3),
                rng.range(0.3, 1.0),
            ]
        })
        .collect();
    // A few random plane waves give the clouds texture.
    let waves: Vec<[f64; 4]> = (0..6)
        .map(|_| {
            [
                rng.normal() * 6.0,
                rng.normal() * 6.0,
                rng.normal() * 6.0,
                rng.range(0.0, 6.3),
            ]
        })
        .collect();
    let mut density = vec![0f32; crate::model::volume::check_shape(nx, ny, nz)?];
    for z in 0..nz {
        for y in 0..ny {
            for x in 0..nx {
                let p = [
                    (x as f64 + 0.5 - nx as f64 / 2.0) / (n / 2.0),
                    (y as f64 + 0.5 - ny as f64 / 2.0) / (n / 2.0),
                    (z as f64 + 0.5 - nz as f64 / 2.0) / (n / 2.0),
                ];
                let mut d = 0.0;
                for b in &blobs {
                    let q = ((p[0] - b[0]) / b[3]).powi(2)
                        + ((p[1] - b[1]) / b[4]).powi(2)
                        + ((p[2] - b[2]) / b[5]).powi(2);
                    d += b[6] * (-0.5 * q).exp();
                }
                let texture: f64 = waves
                    .iter()
                    .map(|w| (w[0] * p[0] + w[1] * p[1] + w[2] * p[2] + w[3]).sin())
                    .sum::<f64>()
                    / waves.len() as f64;
                let r2 = p[0] * p[0] + p[1] * p[1] + p[2] * p[2];
                let cavity = 1.0 - (-r2 / 0.02).exp();
                let edge = (-(r2 / 0.8).powi(3)).exp();
                density[(z * ny + y) * nx + x] =
                    (d * (1.0 + 0.5 * texture) * cavity * edge).max(0.0) as f32;
            }
        }
    }
    let mean = density.iter().map(|&v| v as f64).sum::<f64>() / density.len() as f64;
    if mean > 0.0 {
        let target = tau / (kappa * h * n / 2.0);
        let s = (target / mean) as f32;
        density.iter_mut().for_each(|v| *v *= s);
    }
    Volume::from_density(nx, ny, nz, h, density)
}
