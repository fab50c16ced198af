//! Stage-2 audio augmentation on front-end features: other voices, microphones and rooms
//! simulated on the training take's features, so that one speaker's recording teaches the
//! generator to follow speech rather than that speaker's spectrum.
//!
//! A window's feature rows `[T, n_mels + 2]` (log mel energies, log energy, peak amplitude;
//! see [`crate::stream::frontend`]) are changed, with probability [`Augment::prob`], by
//!
//! 1. a vocal-tract-length warp: the mel spectrum is read at frequency `f / α` for a random
//!    `α` (a voice with formants `α` times higher), interpolated between bands;
//! 2. a microphone colour: a spectral tilt plus two smooth random ripples (log domain);
//! 3. half of the time, a stationary noise floor at a random signal-to-noise ratio, added in
//!    the power domain to every band and to the energy;
//! 4. a gain residual the loudness normaliser would leave (log channels shift, the peak by the
//!    square root of the power ratio);
//! 5. with probability [`Augment::band_limit`], a band-limited channel (a telephone, a
//!    laptop): the bands below a random low cut and above a random high cut fall off at
//!    24 dB per octave, and the energy follows each frame's change of mean band power;
//! 6. with probability [`Augment::room`], a room: every band's power gets an exponentially
//!    decaying tail of itself (a random reverberation time and wet level), causal as a real
//!    room is.
//!
//! All draws come from one [`Rng`] per window, so a training step is a function of its seed.

use super::batch::Rng;
use crate::stream::frontend::{FrontEndConfig, hz_to_mel};

/// Augmentation strength. `prob = 0` leaves every window unchanged.
#[derive(Clone, Debug, PartialEq)]
pub struct Augment {
    /// Probability that a window is augmented.
    pub prob: f64,
    /// Largest relative vocal-tract warp (`α` in `1 ± warp`).
    pub warp: f64,
    /// Largest spectral tilt across the bands (dB from the lowest to the highest band).
    pub tilt_db: f64,
    /// Largest amplitude of each ripple (dB).
    pub ripple_db: f64,
    /// Range of the noise floor's signal-to-noise ratio (dB, relative to the window's mean
    /// band level).
    pub snr_db: (f64, f64),
    /// Largest gain residual (dB).
    pub gain_db: f64,
    /// Probability (within an augmented window) of a band-limited channel.
    pub band_limit: f64,
    /// Probability (within an augmented window) of a room's reverberation.
    pub room: f64,
}

impl Augment {
    /// The settings of `--augment prob`.
    pub fn with_prob(prob: f64) -> Self {
        Self {
            prob,
            warp: 0.12,
            tilt_db: 12.0,
            ripple_db: 3.0,
            snr_db: (5.0, 30.0),
            gain_db: 6.0,
            band_limit: 0.0,
            room: 0.0,
        }
    }

    /// [`Self::with_prob`] plus channels and rooms (`--augment-rooms rooms`): each augmented
    /// window is band-limited with probability `rooms` and reverberant with probability
    /// `rooms`.
    pub fn with_rooms(prob: f64, rooms: f64) -> Self {
        Self {
            band_limit: rooms,
            room: rooms,
            ..Self::with_prob(prob)
        }
    }

    /// Augments the rows of one window in place: `rows` is `[T, cfg.dims()]`.
    pub fn window(&self, rows: &mut [f32], cfg: &FrontEndConfig, rng: &mut Rng) {
        let dims = cfg.dims();
        let m = cfg.n_mels;
        if dims == 0 || !rows.len().is_multiple_of(dims) || rng.uniform_f64() >= self.prob {
            return;
        }
        let ln_db = std::f64::consts::LN_10 / 10.0;
        let frames = rows.len() / dims;
        // 1. Warp: for each band, the fractional band its content comes from.
        let alpha = rng.range(1.0 - self.warp, 1.0 + self.warp);
        let source = warp_sources(cfg, alpha);
        // 2. Colour: tilt plus two ripples, in natural-log power units per band.
        let tilt = rng.range(-self.tilt_db, self.tilt_db) * ln_db;
        let mut colour: Vec<f64> = (0..m)
            .map(|j| tilt * (j as f64 / (m.max(2) - 1) as f64 - 0.5))
            .collect();
        for _ in 0..2 {
            let amp = rng.range(0.0, self.ripple_db) * ln_db;
            let cycles = rng.range(0.5, 3.0);
            let phase = rng.range(0.0, std::f64::consts::TAU);
            for (j, c) in colour.iter_mut().enumerate() {
                let x = j as f64 / m as f64;
                *c += amp * (std::f64::consts::TAU * cycles * x + phase).sin();
            }
        }
        // The energy follows the mean power change of the colour.
        let energy_shift = (colour.iter().map(|c| c.exp()).sum::<f64>() / m as f64).ln();
        let noisy = rng.uniform_f64() < 0.5;
        let snr = rng.range(self.snr_db.0, self.snr_db.1) * ln_db;
        let noise_tilt = rng.range(-self.tilt_db, self.tilt_db) * ln_db;
        let gain = rng.range(-self.gain_db, self.gain_db) * ln_db;

        let mut band = vec![0f64; m];
        for t in 0..frames {
            let row = &mut rows[t * dims..(t + 1) * dims];
            for (j, b) in band.iter_mut().enumerate() {
                let x = source[j];
                let k = (x.floor() as usize).min(m - 1);
                let k1 = (k + 1).min(m - 1);
                let w = x - k as f64;
                *b = (1.0 - w) * row[k] as f64 + w * row[k1] as f64 + colour[j];
            }
            for (j, b) in band.iter().enumerate() {
                row[j] = *b as f32;
            }
            row[m] = (row[m] as f64 + energy_shift) as f32;
        }
        // 3. Noise floor relative to the window's mean level of each band and of the energy.
        if noisy {
            add_noise_floor(rows, dims, m, snr, noise_tilt);
        }
        // 4. Gain residual.
        let peak = (gain / 2.0).exp();
        for t in 0..frames {
            let row = &mut rows[t * dims..(t + 1) * dims];
            for v in &mut row[..=m] {
                *v = (*v as f64 + gain) as f32;
            }
            row[m + 1] = (row[m + 1] as f64 * peak) as f32;
        }
        // 5, 6. Channel and room; their draws come after the others', so windows without
        // them draw exactly as before.
        if self.band_limit > 0.0 && rng.uniform_f64() < self.band_limit {
            let low = rng.range(80f64.ln(), 400f64.ln()).exp();
            let high = rng.range(3000f64.ln(), 7000f64.ln()).exp();
            band_limit(rows, cfg, low, high);
        }
        if self.room > 0.0 && rng.uniform_f64() < self.room {
            let rt60 = rng.range(0.2, 0.9);
            let wet_db = rng.range(-9.0, 0.0);
            reverberate(rows, dims, m, rt60, wet_db * ln_db);
        }
    }

    /// Augments every window of a batch's features `[B, T, cfg.dims()]` (flattened), each
    /// with its own stream `Rng::derive(seed, [path.., window])`.
    pub fn batch(
        &self,
        features: &mut [f32],
        windows: usize,
        cfg: &FrontEndConfig,
        seed: u64,
        path: &[u64],
    ) {
        if windows == 0 || !features.len().is_multiple_of(windows) {
            return;
        }
        let per = features.len() / windows;
        for (i, w) in features.chunks_mut(per).enumerate() {
            let mut p = path.to_vec();
            p.push(i as u64);
            self.window(w, cfg, &mut Rng::derive(seed, &p));
        }
    }
}

/// For each mel band, the fractional band its content comes from under a frequency warp by
/// `alpha`.
fn warp_sources(cfg: &FrontEndConfig, alpha: f64) -> Vec<f64> {
    let m = cfg.n_mels;
    let (lo, hi) = (hz_to_mel(cfg.f_min), hz_to_mel(cfg.f_max));
    cfg.band_centres()
        .iter()
        .map(|&f| {
            let mel = hz_to_mel((f as f64 / alpha) as f32);
            let x = (mel - lo) / (hi - lo) * (m + 1) as f32 - 1.0;
            (x as f64).clamp(0.0, (m - 1) as f64)
        })
        .collect()
}

/// Adds a noise floor `snr` (natural-log power) below the window's mean level of each of the
/// `m` bands (tilted by `noise_tilt`) and of the energy channel `m`; `rows` is `[T, dims]`.
fn add_noise_floor(rows: &mut [f32], dims: usize, m: usize, snr: f64, noise_tilt: f64) {
    let frames = rows.len() / dims;
    for j in 0..=m {
        let mean =
            (0..frames).map(|t| rows[t * dims + j] as f64).sum::<f64>() / frames.max(1) as f64;
        let colour = if j < m {
            noise_tilt * (j as f64 / (m.max(2) - 1) as f64 - 0.5)
        } else {
            0.0
        };
        let floor = mean - snr + colour;
        for t in 0..frames {
            let v = &mut rows[t * dims + j];
            *v = log_add(*v as f64, floor) as f32;
        }
    }
}

/// Attenuates the bands outside `low..high` Hz by 24 dB per octave beyond the cut; the energy
/// channel moves by each frame's change of mean band power. `rows` is `[T, cfg.dims()]`.
fn band_limit(rows: &mut [f32], cfg: &FrontEndConfig, low: f64, high: f64) {
    let (dims, m) = (cfg.dims(), cfg.n_mels);
    let ln_db = std::f64::consts::LN_10 / 10.0;
    let atten: Vec<f64> = cfg
        .band_centres()
        .iter()
        .map(|&f| {
            let f = f as f64;
            let octaves = if f < low {
                (low / f).log2()
            } else if f > high {
                (f / high).log2()
            } else {
                0.0
            };
            -24.0 * octaves * ln_db
        })
        .collect();
    for row in rows.chunks_exact_mut(dims) {
        let before: f64 = row[..m].iter().map(|&v| (v as f64).exp()).sum();
        let mut after = 0f64;
        for (v, a) in row[..m].iter_mut().zip(&atten) {
            *v = (*v as f64 + a) as f32;
            after += (*v as f64).exp();
        }
        if before > 0.0 && after > 0.0 {
            row[m] = (row[m] as f64 + (after / before).ln()) as f32;
        }
    }
}

/// Adds to every log channel `0..=m` an exponentially decaying tail of its own power: reverberation
/// time `rt60` s (60 dB of decay) at 30 frames per second, the tail's level `wet` (natural-log
/// power ratio) relative to the direct sound. `rows` is `[T, dims]`.
fn reverberate(rows: &mut [f32], dims: usize, m: usize, rt60: f64, wet: f64) {
    let frames = rows.len() / dims;
    let decay = (-6.0 * std::f64::consts::LN_10 / (rt60 * crate::motion::FPS as f64)).exp();
    for j in 0..=m {
        // The tail's power as a natural log (-inf before the first frame).
        let mut tail = f64::NEG_INFINITY;
        for t in 0..frames {
            let v = &mut rows[t * dims + j];
            let direct = *v as f64;
            *v = log_add(direct, wet + tail) as f32;
            tail = log_add(decay.ln() + tail, (1.0 - decay).ln() + direct);
        }
    }
}

/// `ln(e^a + e^b)`.
fn log_add(a: f64, b: f64) -> f64 {
    let (hi, lo) = if a > b { (a, b) } else { (b, a) };
    hi + (lo - hi).exp().ln_1p()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rows(cfg: &FrontEndConfig, frames: usize) -> Vec<f32> {
        let dims = cfg.dims();
        (0..frames * dims)
            .map(|i| {
                let (t, j) = (i / dims, i % dims);
                if j == dims - 1 {
                    0.3
                } else {
                    -8.0 + (t as f32 * 0.7).sin() * 3.0 - j as f32 * 0.05
                }
            })
            .collect()
    }

    #[test]
    fn probability_zero_changes_nothing_and_draws_are_seeded() {
        let cfg = FrontEndConfig::default();
        let orig = rows(&cfg, 20);
        let mut a = orig.clone();
        Augment::with_prob(0.0).batch(&mut a, 2, &cfg, 5, &[1]);
        assert_eq!(a, orig);
        let aug = Augment::with_prob(1.0);
        let (mut b, mut c) = (orig.clone(), orig.clone());
        aug.batch(&mut b, 2, &cfg, 5, &[1]);
        aug.batch(&mut c, 2, &cfg, 5, &[1]);
        assert_eq!(b, c);
        assert_ne!(b, orig);
        let mut d = orig.clone();
        aug.batch(&mut d, 2, &cfg, 6, &[1]);
        assert_ne!(b, d);
        assert!(b.iter().all(|v| v.is_finite()));
    }

    #[test]
    fn identity_settings_keep_the_rows_and_the_noise_floor_only_raises() {
        let cfg = FrontEndConfig::default();
        let orig = rows(&cfg, 16);
        let mut flat = Augment {
            prob: 1.0,
            warp: 0.0,
            tilt_db: 0.0,
            ripple_db: 0.0,
            snr_db: (1000.0, 1000.0),
            gain_db: 0.0,
            band_limit: 0.0,
            room: 0.0,
        };
        let mut a = orig.clone();
        flat.window(&mut a, &cfg, &mut Rng::new(3));
        for (x, y) in a.iter().zip(&orig) {
            assert!((x - y).abs() < 1e-4, "{x} vs {y}");
        }
        // A loud noise floor: every log channel at least its old value, quiet frames lifted.
        flat.snr_db = (0.0, 0.0);
        let dims = cfg.dims();
        let mut lifted = false;
        for seed in 0..8 {
            let mut b = orig.clone();
            flat.window(&mut b, &cfg, &mut Rng::new(seed));
            for (i, (x, y)) in b.iter().zip(&orig).enumerate() {
                if i % dims < dims - 1 {
                    assert!(*x >= *y - 1e-4);
                    lifted |= *x > *y + 0.5;
                }
            }
        }
        assert!(lifted);
    }

    #[test]
    fn channels_cut_the_outer_bands_and_rooms_only_add_a_tail() {
        let cfg = FrontEndConfig::default();
        let (dims, m) = (cfg.dims(), cfg.n_mels);
        let orig = rows(&cfg, 30);
        let mut cut = orig.clone();
        band_limit(&mut cut, &cfg, 300.0, 3400.0);
        let centres = cfg.band_centres();
        for t in 0..30 {
            for j in 0..m {
                let d = cut[t * dims + j] - orig[t * dims + j];
                let f = centres[j] as f64;
                if (300.0..=3400.0).contains(&f) {
                    assert!(d.abs() < 1e-5);
                } else {
                    // 24 dB per octave beyond the cut, in natural-log power.
                    let octaves = if f < 300.0 {
                        (300.0 / f).log2()
                    } else {
                        (f / 3400.0).log2()
                    };
                    let want = -24.0 * octaves * std::f64::consts::LN_10 / 10.0;
                    assert!(
                        (d as f64 - want).abs() < 1e-4,
                        "band {j} ({f} Hz): {d} vs {want}"
                    );
                }
            }
            assert!(cut[t * dims + m] < orig[t * dims + m]);
        }
        let mut wet = orig.clone();
        reverberate(&mut wet, dims, m, 0.6, 0.0);
        for (i, (x, y)) in wet.iter().zip(&orig).enumerate() {
            if i % dims <= m {
                assert!(*x >= *y - 1e-5);
            } else {
                assert_eq!(x, y);
            }
        }
        // The first frame has no tail yet; later frames do.
        assert!((wet[0] - orig[0]).abs() < 1e-5);
        assert!(wet[10 * dims] > orig[10 * dims] + 0.01);
        // Off by default: `with_prob` draws and changes exactly what it did before.
        let (mut a, mut b) = (orig.clone(), orig.clone());
        Augment::with_prob(1.0).window(&mut a, &cfg, &mut Rng::new(9));
        Augment::with_rooms(1.0, 0.0).window(&mut b, &cfg, &mut Rng::new(9));
        assert_eq!(a, b);
    }

    #[test]
    fn band_centres_rise_inside_the_filter_range() {
        let cfg = FrontEndConfig::default();
        let c = cfg.band_centres();
        assert_eq!(c.len(), cfg.n_mels);
        assert!(c.windows(2).all(|w| w[0] < w[1]));
        assert!(c[0] > cfg.f_min && c[c.len() - 1] < cfg.f_max);
    }
}
