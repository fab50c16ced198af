//! The configuration of a whole model: the generator and its five VQ networks. The same type
//! sizes the official model ([`ModelConfig::official`]) and the streaming one
//! ([`ModelConfig::default_stream`]); checkpoints carry it as a JSON sidecar.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::{ModelError, Result};
use crate::generator::GeneratorConfig;
use crate::skeleton::Part;
use crate::vq::VqConfig;

/// The generator, the four part VQ-VAEs and the global-motion autoencoder.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelConfig {
    pub generator: GeneratorConfig,
    pub face: VqConfig,
    pub upper: VqConfig,
    pub hands: VqConfig,
    pub lower: VqConfig,
    /// The global-motion autoencoder (`codebook` 0).
    pub global: VqConfig,
    /// The word vocabulary of a word-conditioned model, in id order from id 4 (ids 0..4
    /// are PAD, SOS, EOS, UNK); empty for an audio-only model, whose every word is PAD.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub words: Vec<String>,
}

impl ModelConfig {
    /// `PATH.json`: the sidecar holding the configuration of the checkpoint `PATH`.
    pub fn sidecar_path(weights: &Path) -> PathBuf {
        let mut s = weights.as_os_str().to_owned();
        s.push(".json");
        PathBuf::from(s)
    }

    /// True when the model was trained with words ([`Self::words`] is not empty).
    pub fn uses_words(&self) -> bool {
        !self.words.is_empty()
    }

    /// Word -> id of [`Self::words`] (ids from 4; empty for an audio-only model).
    pub fn vocab_map(&self) -> std::collections::HashMap<String, u32> {
        self.words
            .iter()
            .enumerate()
            .map(|(i, w)| (w.clone(), i as u32 + 4))
            .collect()
    }

    /// Reads the configuration sidecar of the checkpoint `weights`.
    pub fn read_sidecar(weights: &Path) -> Result<Self> {
        let path = Self::sidecar_path(weights);
        let text = std::fs::read_to_string(&path).map_err(|e| ModelError::file(&path, e))?;
        serde_json::from_str(&text).map_err(|e| ModelError::file(&path, e))
    }

    /// The published configuration (`configs/mambatalk.yaml` and the `cnn_vqvae_*_30.yaml`).
    pub fn official() -> Self {
        Self::with_vqs(GeneratorConfig::official(), false)
    }

    /// The default `stream` model (docs/MODEL.md): causal everywhere.
    pub fn default_stream() -> Self {
        Self::with_vqs(GeneratorConfig::stream_default(), true)
    }

    /// `generator` with the five VQ networks at the official depths (2 layers for face,
    /// upper, hands; 4 for lower and global), width and codebook `vae_codebook_size`.
    pub fn with_vqs(generator: GeneratorConfig, causal: bool) -> Self {
        let k = generator.vae_codebook_size;
        let vq = |layers, dims, codebook| VqConfig {
            layers,
            width: k,
            dims,
            codebook,
            beta: 1.0,
            causal,
        };
        Self {
            face: vq(2, Part::Face.vq_dims(), k),
            upper: vq(2, Part::Upper.vq_dims(), k),
            hands: vq(2, Part::Hands.vq_dims(), k),
            lower: vq(4, Part::Lower.vq_dims(), k),
            global: VqConfig {
                beta: 0.0,
                ..vq(4, Part::Lower.vq_dims(), 0)
            },
            generator,
            words: Vec::new(),
        }
    }

    /// True for the causal streaming configuration.
    pub fn is_stream(&self) -> bool {
        self.generator.stream.is_some()
    }

    /// The stream model's audio front end (the default one for an official configuration).
    pub fn front_end(&self) -> crate::stream::frontend::FrontEndConfig {
        self.generator
            .stream
            .as_ref()
            .map(|s| s.front_end.clone())
            .unwrap_or_default()
    }

    /// Checks widths and layouts, and that causality is consistent: a stream generator needs
    /// causal VQ decoders, the official one symmetric ones.
    pub fn validate(&self) -> Result<()> {
        self.generator.validate().map_err(ModelError::Config)?;
        let k = self.generator.vae_codebook_size;
        let causal = self.is_stream();
        for (name, vq, dims) in [
            ("face", &self.face, Part::Face.vq_dims()),
            ("upper", &self.upper, Part::Upper.vq_dims()),
            ("hands", &self.hands, Part::Hands.vq_dims()),
            ("lower", &self.lower, Part::Lower.vq_dims()),
            // The global-motion autoencoder reads the lower-body vector.
            ("global", &self.global, Part::Lower.vq_dims()),
        ] {
            if vq.dims != dims {
                return Err(ModelError::Config(format!(
                    "{name} VQ network has {} input dims, the layout needs {dims}",
                    vq.dims
                )));
            }
            if vq.causal != causal {
                return Err(ModelError::Config(format!(
                    "{name} VQ network must be {} like the generator",
                    if causal { "causal" } else { "symmetric" }
                )));
            }
            if name != "global" && (vq.codebook != k || vq.width != k) {
                return Err(ModelError::Config(format!(
                    "{name} VQ-VAE codebook {}x{} must match the generator's vae_codebook_size {k}",
                    vq.codebook, vq.width
                )));
            }
        }
        Ok(())
    }
}
