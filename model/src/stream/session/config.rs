//! The per-session inputs: [`Word`] timings and the [`SessionConfig`].

use crate::motion::Motion;

/// A word with its timing on the audio clock (seconds from the stream start).
#[derive(Clone, Debug, PartialEq)]
pub struct Word {
    pub word: String,
    pub start: f64,
    pub end: f64,
}

impl Word {
    /// The spoken words of a TextGrid's first tier (BEAT2: `words`) that overlap
    /// `[start, end)` seconds, lower-cased, with times relative to `start` and clipped to
    /// the span (silence intervals left out).
    pub fn from_textgrid(
        grid: &crate::data::textgrid::TextGrid,
        start: f64,
        end: f64,
    ) -> Vec<Word> {
        let Some(tier) = grid.tiers.first() else {
            return Vec::new();
        };
        tier.intervals
            .iter()
            .filter(|i| !i.text.trim().is_empty() && i.xmax > start && i.xmin < end)
            .map(|i| Word {
                word: i.text.trim().to_lowercase(),
                start: (i.xmin - start).max(0.0),
                end: (i.xmax - start).min(end - start),
            })
            .collect()
    }
}

/// Per-session settings.
#[derive(Clone, Debug, PartialEq)]
pub struct SessionConfig {
    /// Speaker id (`< 25`).
    pub speaker: u32,
    /// Motion intensity: scales every joint rotation except the pelvis, and the expressions.
    pub intensity: f32,
    /// How long a frame waits for word timings, in milliseconds of audio received past the
    /// frame's own look-ahead; 0 = never wait. A frame proceeds as soon as words up to its
    /// instant are known, or after this wait, or at `end_utterance` / `finish`.
    pub word_wait_ms: u32,
    /// Word -> id of the model's vocabulary (PAD = 0, UNK = 3); empty for audio-only models.
    pub vocab: std::collections::HashMap<String, u32>,
    /// Motion of the first frames (rest pose by default).
    pub seed: Option<Motion>,
    /// Seed of the code sampler's noise ([`crate::generator::CodeChoice::Soft`] with noise); the same seed and
    /// input give the same motion.
    pub noise_seed: u64,
}

impl Default for SessionConfig {
    fn default() -> Self {
        Self {
            speaker: 0,
            intensity: 1.0,
            word_wait_ms: 0,
            vocab: Default::default(),
            seed: None,
            noise_seed: 0,
        }
    }
}
