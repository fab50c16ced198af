//! [`Networks`]: the generator, the four part VQ-VAEs and the global-motion autoencoder of a
//! [`ModelConfig`], built once by one builder and shared by both inference paths (the
//! official [`crate::pipeline::OfficialModel`] and the streaming
//! [`crate::stream::session::StreamModel`]).

use candle_core::{DType, Device};
use candle_nn::VarBuilder;

use crate::config::ModelConfig;
use crate::error::Result;
use crate::generator::Generator;
use crate::vq::{Vae, VqVae};
use crate::weights::Weights;

/// Names of the six networks, in builder order; a one-file checkpoint prefixes each tensor
/// with its network's name (`<name>.<state_dict key>`).
pub const NETWORKS: [&str; 6] = ["generator", "face", "upper", "hands", "lower", "global"];

/// The six networks of a model and their configuration.
#[derive(Debug)]
pub struct Networks {
    pub(crate) cfg: ModelConfig,
    pub(crate) generator: Generator,
    pub(crate) face: VqVae,
    pub(crate) upper: VqVae,
    pub(crate) hands: VqVae,
    pub(crate) lower: VqVae,
    pub(crate) global: Vae,
    pub(crate) device: Device,
}

impl Networks {
    /// Builds every network from its own [`VarBuilder`], in the order of [`NETWORKS`]. The
    /// configuration is not validated here (each inference path checks its own kind).
    pub(crate) fn new(cfg: ModelConfig, vbs: [VarBuilder; 6]) -> Result<Self> {
        let [g, f, u, h, l, gl] = vbs;
        let device = g.device().clone();
        Ok(Self {
            generator: Generator::new(cfg.generator.clone(), g)?,
            face: VqVae::new(cfg.face, f)?,
            upper: VqVae::new(cfg.upper, u)?,
            hands: VqVae::new(cfg.hands, h)?,
            lower: VqVae::new(cfg.lower, l)?,
            global: Vae::new(cfg.global, gl)?,
            cfg,
            device,
        })
    }

    /// Builds from one [`VarBuilder`] whose tensors are prefixed by the names of
    /// [`NETWORKS`].
    pub(crate) fn from_prefixed(cfg: ModelConfig, vb: &VarBuilder) -> Result<Self> {
        Self::new(cfg, NETWORKS.map(|name| vb.pp(name)))
    }

    /// Loads six per-network weight sets (in the order of [`NETWORKS`]) strictly: every
    /// tensor used, every tensor present.
    pub(crate) fn from_weights(
        cfg: ModelConfig,
        w: [&Weights; 6],
        device: &Device,
    ) -> Result<Self> {
        let mut all = Weights::default();
        for (name, w) in NETWORKS.iter().zip(w) {
            for key in w.names() {
                if let Some(t) = w.get(&key) {
                    all.insert(format!("{name}.{key}"), t.clone());
                }
            }
        }
        all.build(DType::F32, device, |vb| {
            Self::from_prefixed(cfg, &vb).map_err(|e| candle_core::Error::Msg(e.to_string()))
        })
    }

    /// The configuration.
    pub fn config(&self) -> &ModelConfig {
        &self.cfg
    }

    /// The generator.
    pub fn generator(&self) -> &Generator {
        &self.generator
    }
}
