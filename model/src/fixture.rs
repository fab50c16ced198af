//! Reference fixtures: files of the official PyTorch modules' weights, inputs and outputs, and
//! the checks that run our modules on them.
//!
//! A fixture is `NAME.safetensors` with tensors `weights.<state_dict key>`, `input.<arg>` and
//! `output.<call>.<field>`, plus a JSON sidecar `NAME.json` whose `config` object holds the
//! module's dimensions. When the safetensors file holds no `weights.*`, the weights are read
//! from `NAME_official_format.bin` beside it (an official-format PyTorch checkpoint).
//!
//! [`check`] runs one module kind on a fixture and returns one [`Comparison`] per output
//! tensor, with the tolerance that applies to it (float32 vs float64 noise floors × ~10).

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::str::FromStr;

use candle_core::{DType, Device, Tensor};
use serde_json::Value;

use crate::audio::WavEncoder;
use crate::error::{ModelError, Result};
use crate::generator::{Generator, GeneratorConfig, GeneratorInput};
use crate::mamba::{MambaBlock, MambaConfig, MambaMixer, MambaModel, MambaScan, MambaState};
use crate::rotation as rot;
use crate::vq::{Vae, VqConfig, VqVae};
use crate::weights::Weights;

/// Tolerance of final network outputs.
pub const TOL_OUTPUT: f64 = 1e-5;
/// Tolerance of internal stages (intermediates, states).
pub const TOL_INTERNAL: f64 = 3e-5;
/// Tolerance of the audio encoders' outputs.
pub const TOL_WAV: f64 = 2e-5;
/// Tolerance of rotation conversions (matrices compared near π).
pub const TOL_ROTATION: f64 = 3e-4;
/// Relative tolerance of the VQ perplexity.
pub const RTOL_PERPLEXITY: f64 = 5e-6;

/// A loaded fixture.
#[derive(Debug)]
pub struct Fixture {
    /// File stem, e.g. `mamba_mixer`.
    pub name: String,
    /// The module's weights (state_dict names).
    pub weights: Weights,
    /// The JSON sidecar.
    pub meta: Value,
    tensors: HashMap<String, Tensor>,
}

impl Fixture {
    /// Reads `path` (`.safetensors`) and its `.json` sidecar.
    pub fn load(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let device = Device::Cpu;
        let all =
            candle_core::safetensors::load(path, &device).map_err(|e| ModelError::file(path, e))?;
        let name = path
            .file_stem()
            .and_then(|s| s.to_str())
            .unwrap_or_default()
            .to_owned();
        let sidecar = path.with_extension("json");
        let meta: Value = std::fs::read_to_string(&sidecar)
            .map_err(|e| ModelError::file(&sidecar, e))
            .and_then(|s| serde_json::from_str(&s).map_err(|e| ModelError::file(&sidecar, e)))?;
        let mut weights = HashMap::new();
        let mut tensors = HashMap::new();
        for (k, v) in all {
            match k.strip_prefix("weights.") {
                Some(w) => {
                    weights.insert(w.to_owned(), v);
                }
                None => {
                    tensors.insert(k, v);
                }
            }
        }
        let bin = official_format_path(path);
        let weights = if weights.is_empty() && bin.exists() {
            Weights::from_pytorch(&bin, &device)?
        } else {
            Weights::from_map(weights)
        };
        Ok(Self {
            name,
            weights,
            meta,
            tensors,
        })
    }

    /// The tensor `input.*` / `output.*` called `name`.
    pub fn tensor(&self, name: &str) -> Result<&Tensor> {
        self.tensors.get(name).ok_or_else(|| {
            ModelError::Input(format!("fixture {} has no tensor `{name}`", self.name))
        })
    }

    /// True when the fixture holds `name`.
    pub fn has(&self, name: &str) -> bool {
        self.tensors.contains_key(name)
    }

    /// `config.<key>` as an integer.
    pub fn config_usize(&self, key: &str) -> Result<usize> {
        self.meta["config"][key]
            .as_u64()
            .map(|v| v as usize)
            .ok_or_else(|| {
                ModelError::Config(format!(
                    "fixture {}: config.{key} is missing or not an integer",
                    self.name
                ))
            })
    }

    /// `config.<key>` as a float.
    pub fn config_f64(&self, key: &str) -> Result<f64> {
        self.meta["config"][key].as_f64().ok_or_else(|| {
            ModelError::Config(format!(
                "fixture {}: config.{key} is missing or not a number",
                self.name
            ))
        })
    }

    /// `config.<key>` as an integer, or `default` when absent.
    pub fn config_usize_or(&self, key: &str, default: usize) -> usize {
        self.meta["config"][key]
            .as_u64()
            .map_or(default, |v| v as usize)
    }
}

/// `NAME_official_format.bin` beside `NAME.safetensors`.
pub fn official_format_path(path: &Path) -> PathBuf {
    let stem = path
        .file_stem()
        .and_then(|s| s.to_str())
        .unwrap_or_default();
    path.with_file_name(format!("{stem}_official_format.bin"))
}

/// One output compared with its reference.
#[derive(Clone, Debug)]
pub struct Comparison {
    /// The reference tensor's name.
    pub name: String,
    /// Max abs difference (floats), relative difference (when `relative`), or number of
    /// differing elements (integers).
    pub diff: f64,
    /// The bound `diff` must not exceed.
    pub tolerance: f64,
    /// `diff` is relative to the reference value.
    pub relative: bool,
}

impl Comparison {
    /// `diff <= tolerance` (and not NaN).
    pub fn passed(&self) -> bool {
        self.diff <= self.tolerance
    }
}

/// The module kinds a fixture can hold.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FixtureModule {
    MambaMixer,
    MambaBlock,
    MambaScan,
    MambaModel,
    WavEncoder,
    VqVae,
    Vae,
    MambaTalk,
    Rotations,
}

impl FromStr for FixtureModule {
    type Err = ModelError;
    fn from_str(s: &str) -> Result<Self> {
        Ok(match s {
            "mamba_mixer" => Self::MambaMixer,
            "mamba_block" => Self::MambaBlock,
            "mamba_scan" => Self::MambaScan,
            "mamba_model" => Self::MambaModel,
            "wav_encoder" => Self::WavEncoder,
            "vqvae" => Self::VqVae,
            "vae" => Self::Vae,
            "mambatalk" => Self::MambaTalk,
            "rotations" => Self::Rotations,
            other => {
                return Err(ModelError::Input(format!(
                    "unknown module `{other}` (expected mamba_mixer, mamba_block, mamba_scan, mamba_model, wav_encoder, vqvae, vae, mambatalk or rotations)"
                )));
            }
        })
    }
}

/// Runs `module` on `fx` and compares every reference output it produces.
pub fn check(module: FixtureModule, fx: &Fixture) -> Result<Vec<Comparison>> {
    let mut c = Checker { fx, out: vec![] };
    match module {
        FixtureModule::MambaMixer => c.mamba_mixer()?,
        FixtureModule::MambaBlock => c.mamba_block()?,
        FixtureModule::MambaScan => c.mamba_scan()?,
        FixtureModule::MambaModel => c.mamba_model()?,
        FixtureModule::WavEncoder => c.wav_encoder()?,
        FixtureModule::VqVae => c.vqvae()?,
        FixtureModule::Vae => c.vae()?,
        FixtureModule::MambaTalk => c.mambatalk()?,
        FixtureModule::Rotations => c.rotations()?,
    }
    if c.out.is_empty() {
        return Err(ModelError::Input(format!(
            "fixture {} has none of the outputs of this module",
            fx.name
        )));
    }
    Ok(c.out)
}

struct Checker<'a> {
    fx: &'a Fixture,
    out: Vec<Comparison>,
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> Result<f64> {
    if a.dims() != b.dims() {
        return Err(ModelError::Input(format!(
            "shape {:?} vs reference {:?}",
            a.dims(),
            b.dims()
        )));
    }
    let d = (a.to_dtype(DType::F64)? - b.to_dtype(DType::F64)?)?
        .abs()?
        .flatten_all()?
        .max(0)?
        .to_scalar::<f64>()?;
    Ok(if d.is_nan() { f64::INFINITY } else { d })
}

impl Checker<'_> {
    fn build<M>(
        &self,
        f: impl FnOnce(candle_nn::VarBuilder) -> candle_core::Result<M>,
    ) -> Result<M> {
        self.fx.weights.build(DType::F32, &Device::Cpu, f)
    }

    fn input(&self, name: &str) -> Result<&Tensor> {
        self.fx.tensor(&format!("input.{name}"))
    }

    /// Compares `ours` with `output.<name>` when the fixture has it.
    fn cmp(&mut self, name: &str, ours: &Tensor, tolerance: f64) -> Result<()> {
        let key = format!("output.{name}");
        if !self.fx.has(&key) {
            return Ok(());
        }
        let reference = self.fx.tensor(&key)?;
        let diff =
            max_abs_diff(ours, reference).map_err(|e| ModelError::Input(format!("{key}: {e}")))?;
        self.out.push(Comparison {
            name: key,
            diff,
            tolerance,
            relative: false,
        });
        Ok(())
    }

    /// Integer outputs must match exactly: `diff` counts differing elements.
    fn cmp_exact(&mut self, name: &str, ours: &Tensor) -> Result<()> {
        let key = format!("output.{name}");
        if !self.fx.has(&key) {
            return Ok(());
        }
        let reference = self.fx.tensor(&key)?;
        if reference.elem_count() != ours.elem_count() {
            return Err(ModelError::Input(format!(
                "{key}: {} elements vs reference {}",
                ours.elem_count(),
                reference.elem_count()
            )));
        }
        let a = ours.flatten_all()?.to_dtype(DType::I64)?.to_vec1::<i64>()?;
        let b = reference
            .flatten_all()?
            .to_dtype(DType::I64)?
            .to_vec1::<i64>()?;
        let wrong = a.iter().zip(&b).filter(|(x, y)| x != y).count();
        self.out.push(Comparison {
            name: key,
            diff: wrong as f64,
            tolerance: 0.0,
            relative: false,
        });
        Ok(())
    }

    fn cmp_relative(&mut self, name: &str, ours: f64, rtol: f64) -> Result<()> {
        let key = format!("output.{name}");
        if !self.fx.has(&key) {
            return Ok(());
        }
        let reference = self
            .fx
            .tensor(&key)?
            .flatten_all()?
            .to_dtype(DType::F64)?
            .to_vec1::<f64>()?;
        let r = reference.first().copied().unwrap_or(f64::NAN);
        let diff = ((ours - r) / r.abs().max(1e-30)).abs();
        self.out.push(Comparison {
            name: key,
            diff: if diff.is_nan() { f64::INFINITY } else { diff },
            tolerance: rtol,
            relative: true,
        });
        Ok(())
    }

    fn states(&mut self, prefix: &str, state: &MambaState, suffix: &str) -> Result<()> {
        let dev = Device::Cpu;
        self.cmp(
            &format!("{prefix}conv_state{suffix}"),
            &state.conv_tensor(&dev)?,
            TOL_INTERNAL,
        )?;
        self.cmp(
            &format!("{prefix}ssm_state{suffix}"),
            &state.ssm_tensor(&dev)?,
            TOL_INTERNAL,
        )
    }

    fn mamba_mixer(&mut self) -> Result<()> {
        let fx = self.fx;
        let cfg = MambaConfig {
            d_model: fx.config_usize("d_model")?,
            d_state: fx.config_usize_or("d_state", 16),
            d_conv: fx.config_usize_or("d_conv", 4),
            expand: fx.config_usize_or("expand", 2),
            dt_rank: fx
                .config_usize("dt_rank")
                .or_else(|_| fx.config_usize("d_model").map(|d| d.div_ceil(16)))?,
        };
        let mixer = self.build(|vb| MambaMixer::new(cfg, vb))?;
        let x = self.input("hidden_states")?.clone();
        let (b, t, _) = x.dims3()?;
        self.cmp("forward", &mixer.forward(&x)?, TOL_OUTPUT)?;

        // One token at a time from the zero state.
        let dev = Device::Cpu;
        let mut state = MambaState::zeros(&cfg, b);
        let (mut outs, mut convs, mut ssms) = (vec![], vec![], vec![]);
        for i in 0..t {
            outs.push(mixer.forward_with_state(&x.narrow(1, i, 1)?, &mut state)?);
            convs.push(state.conv_tensor(&dev)?);
            ssms.push(state.ssm_tensor(&dev)?);
        }
        self.cmp("step.out", &Tensor::cat(&outs, 1)?, TOL_OUTPUT)?;
        self.cmp(
            "step.conv_state_per_step",
            &Tensor::stack(&convs, 0)?,
            TOL_INTERNAL,
        )?;
        self.cmp(
            "step.ssm_state_per_step",
            &Tensor::stack(&ssms, 0)?,
            TOL_INTERNAL,
        )?;
        self.states("step.", &state, "_final")?;

        // Prefill, then steps.
        let p = fx.config_usize_or("prefill_len", t / 2).min(t);
        let mut state = MambaState::zeros(&cfg, b);
        let mut outs = vec![mixer.forward_with_state(&x.narrow(1, 0, p)?, &mut state)?];
        self.states("prefill.", &state, "")?;
        for i in p..t {
            outs.push(mixer.forward_with_state(&x.narrow(1, i, 1)?, &mut state)?);
        }
        self.cmp("prefill_step.out", &Tensor::cat(&outs, 1)?, TOL_OUTPUT)?;
        self.states("prefill_step.", &state, "_final")
    }

    fn mamba_block(&mut self) -> Result<()> {
        let fx = self.fx;
        let d = fx.config_usize("d_model")?;
        let d_int = fx.config_usize("d_intermediate_arg")?;
        let block = self.build(|vb| MambaBlock::new(d, d_int, vb))?;
        let cfg = *block.mixer_config();
        let x = self.input("hidden_states")?.clone();
        let r = self.input("residual")?.clone();
        let (b, t, _) = x.dims3()?;
        let (h, res) = block.forward(&x, None, &mut MambaState::zeros(&cfg, b))?;
        self.cmp("forward.hidden_states", &h, TOL_OUTPUT)?;
        self.cmp("forward.residual", &res, TOL_OUTPUT)?;
        let (h, res) = block.forward(&x, Some(&r), &mut MambaState::zeros(&cfg, b))?;
        self.cmp("forward_with_residual.hidden_states", &h, TOL_OUTPUT)?;
        self.cmp("forward_with_residual.residual", &res, TOL_OUTPUT)?;

        let run = |from: usize,
                   state: &mut MambaState,
                   hs: &mut Vec<Tensor>,
                   rs: &mut Vec<Tensor>|
         -> Result<()> {
            for i in from..t {
                let (h, r) = block.forward(&x.narrow(1, i, 1)?, None, state)?;
                hs.push(h);
                rs.push(r);
            }
            Ok(())
        };
        let mut state = MambaState::zeros(&cfg, b);
        let (mut hs, mut rs) = (vec![], vec![]);
        run(0, &mut state, &mut hs, &mut rs)?;
        self.cmp("step.hidden_states", &Tensor::cat(&hs, 1)?, TOL_OUTPUT)?;
        self.cmp("step.residual", &Tensor::cat(&rs, 1)?, TOL_OUTPUT)?;
        self.states("step.", &state, "_final")?;

        let p = fx.config_usize_or("prefill_len", t / 2).min(t);
        let mut state = MambaState::zeros(&cfg, b);
        let (h, r) = block.forward(&x.narrow(1, 0, p)?, None, &mut state)?;
        self.states("prefill.", &state, "")?;
        let (mut hs, mut rs) = (vec![h], vec![r]);
        run(p, &mut state, &mut hs, &mut rs)?;
        self.cmp(
            "prefill_step.hidden_states",
            &Tensor::cat(&hs, 1)?,
            TOL_OUTPUT,
        )?;
        self.cmp("prefill_step.residual", &Tensor::cat(&rs, 1)?, TOL_OUTPUT)?;
        self.states("prefill_step.", &state, "_final")
    }

    fn mamba_scan(&mut self) -> Result<()> {
        let fx = self.fx;
        let (i, o, n, di) = (
            fx.config_usize("in_dim")?,
            fx.config_usize("out_dim")?,
            fx.config_usize("n_layer")?,
            fx.config_usize("d_intermediate_arg")?,
        );
        let scan = self.build(|vb| MambaScan::new(i, o, n, di, vb))?;
        let x = self.input("hidden_states")?.clone();
        let (b, t, _) = x.dims3()?;
        self.cmp("forward", &scan.forward(&x)?, TOL_OUTPUT)?;
        let p = fx.config_usize_or("prefill_len", t / 2).min(t);
        let mut states = scan.zero_states(b);
        let mut outs = vec![scan.forward_with_state(&x.narrow(1, 0, p)?, &mut states)?];
        for (l, s) in states.iter().enumerate() {
            self.states(&format!("prefill.layers.{l}."), s, "")?;
        }
        for k in p..t {
            outs.push(scan.forward_with_state(&x.narrow(1, k, 1)?, &mut states)?);
        }
        self.cmp("prefill_step.out", &Tensor::cat(&outs, 1)?, TOL_OUTPUT)?;
        for (l, s) in states.iter().enumerate() {
            self.states(&format!("prefill_step.layers.{l}."), s, "_final")?;
        }
        Ok(())
    }

    fn mamba_model(&mut self) -> Result<()> {
        let fx = self.fx;
        let (d, n, di) = (
            fx.config_usize("d_model")?,
            fx.config_usize("n_layer")?,
            fx.config_usize("d_intermediate_arg")?,
        );
        let model = self.build(|vb| MambaModel::new(d, n, di, vb))?;
        let x = self.input("hidden_states")?.clone();
        self.cmp("forward", &model.forward(&x)?, TOL_OUTPUT)
    }

    fn wav_encoder(&mut self) -> Result<()> {
        let fx = self.fx;
        let (out_dim, audio_in) = (fx.config_usize("out_dim")?, fx.config_usize("audio_in")?);
        let enc = self.build(|vb| WavEncoder::new(out_dim, audio_in, vb))?;
        for (input, output) in [("audio", "out"), ("audio_test_window", "test_window.out")] {
            let key = format!("input.{input}");
            if !fx.has(&key) {
                continue;
            }
            let a = fx.tensor(&key)?;
            // The 2-channel encoder reads the first two channels of 3-channel features.
            let a = if a.dim(2)? > audio_in {
                a.narrow(2, 0, audio_in)?
            } else {
                a.clone()
            };
            self.cmp(output, &enc.forward(&a)?, TOL_WAV)?;
        }
        Ok(())
    }

    fn vq_config(&self, with_codebook: bool) -> Result<VqConfig> {
        let fx = self.fx;
        Ok(VqConfig {
            layers: fx.config_usize("vae_layer")?,
            width: fx.config_usize("vae_length")?,
            dims: fx.config_usize("vae_test_dim")?,
            codebook: if with_codebook {
                fx.config_usize("vae_codebook_size")?
            } else {
                0
            },
            beta: if with_codebook {
                fx.config_f64("vae_quantizer_lambda").unwrap_or(1.0)
            } else {
                0.0
            },
            causal: false,
        })
    }

    fn vqvae(&mut self) -> Result<()> {
        let cfg = self.vq_config(true)?;
        let vq = self.build(|vb| VqVae::new(cfg, vb))?;
        let x = self.input("motion")?.clone();
        let latent = vq.encode(&x)?;
        self.cmp("encoder_latent", &latent, TOL_OUTPUT)?;
        let idx = vq.map2index(&x)?;
        self.cmp_exact("map2index", &idx)?;
        self.cmp_exact("quantizer.min_encoding_indices", &idx.flatten_all()?)?;
        self.cmp("map2latent", &vq.map2latent(&x)?, TOL_OUTPUT)?;
        self.cmp("decode_from_indices", &vq.decode(&idx)?, TOL_OUTPUT)?;
        self.cmp(
            "decoder_on_encoder_latent",
            &vq.decode_latent(&latent)?,
            TOL_OUTPUT,
        )?;
        let f = vq.forward(&x)?;
        self.cmp("forward.poses_feat", &f.poses_feat, TOL_OUTPUT)?;
        self.cmp(
            "forward.embedding_loss",
            &f.embedding_loss.reshape(1)?,
            TOL_OUTPUT,
        )?;
        self.cmp_relative(
            "forward.perplexity",
            f.perplexity.to_scalar::<f32>()? as f64,
            RTOL_PERPLEXITY,
        )?;
        self.cmp("forward.rec_pose", &f.rec_pose, TOL_OUTPUT)
    }

    fn vae(&mut self) -> Result<()> {
        let cfg = self.vq_config(false)?;
        let vae = self.build(|vb| Vae::new(cfg, vb))?;
        let x = self.input("motion")?.clone();
        self.cmp("encoder_latent", &vae.encode(&x)?, TOL_OUTPUT)?;
        self.cmp("forward.rec_pose", &vae.forward(&x)?, TOL_OUTPUT)
    }

    fn mambatalk(&mut self) -> Result<()> {
        let fx = self.fx;
        let cfg = GeneratorConfig {
            hidden_size: fx.config_usize("hidden_size")?,
            audio_f: fx.config_usize("audio_f")?,
            motion_f: fx.config_usize("motion_f")?,
            vae_codebook_size: fx.config_usize("vae_codebook_size")?,
            pose_length: fx.config_usize("pose_length")?,
            pre_frames: fx.config_usize("pre_frames")?,
            pose_dims: fx.config_usize("pose_dims")?,
            word_index_num: fx
                .config_usize("word_vocab")
                .or_else(|_| fx.config_usize("word_index_num"))?,
            word_dims: fx.config_usize("word_dims")?,
            stream: None,
        };
        let generator = self.build(|vb| Generator::new(cfg, vb))?;
        let t = |name: &str| fx.tensor(&format!("input.{name}"));
        let (audio, words, speakers, motion) =
            (t("in_audio")?, t("in_word")?, t("in_id")?, t("in_motion")?);
        let mut trace = BTreeMap::new();
        let input = GeneratorInput {
            audio,
            words,
            speakers,
            motion,
            mask: t("mask")?,
        };
        let out = generator.forward_traced(&input, Some(&mut trace))?;
        let named = |o: &crate::generator::GeneratorOutput| {
            [
                ("rec_face", o.rec_face.clone()),
                ("rec_upper", o.rec_upper.clone()),
                ("rec_lower", o.rec_lower.clone()),
                ("rec_hands", o.rec_hands.clone()),
                ("cls_face", o.cls_face.clone()),
                ("cls_upper", o.cls_upper.clone()),
                ("cls_lower", o.cls_lower.clone()),
                ("cls_hands", o.cls_hands.clone()),
            ]
        };
        for (name, t) in named(&out) {
            self.cmp(name, &t, TOL_OUTPUT)?;
        }
        for (name, t) in &trace {
            self.cmp(&format!("intermediate.{name}"), t, TOL_INTERNAL)?;
        }
        if fx.has("input.mask_random") {
            let input = GeneratorInput {
                mask: t("mask_random")?,
                ..input
            };
            let out = generator.forward(&input)?;
            for (name, t) in named(&out) {
                self.cmp(&format!("random_mask.{name}"), &t, TOL_OUTPUT)?;
            }
        }
        Ok(())
    }

    fn rotations(&mut self) -> Result<()> {
        for (set, input) in [("random", "axis_angle_random"), ("edge", "axis_angle_edge")] {
            let aa = self.input(input)?.clone();
            let m = rot::axis_angle_to_matrix_t(&aa)?;
            let q = rot::matrix_to_quaternion_t(&m)?;
            self.cmp(
                &format!("{set}.axis_angle_to_quaternion"),
                &rot::axis_angle_to_quaternion_t(&aa)?,
                TOL_ROTATION,
            )?;
            self.cmp(&format!("{set}.axis_angle_to_matrix"), &m, TOL_ROTATION)?;
            let d6 = rot::matrix_to_rot6d_t(&m)?;
            self.cmp(&format!("{set}.matrix_to_rotation_6d"), &d6, TOL_ROTATION)?;
            self.cmp(
                &format!("{set}.rotation_6d_to_matrix"),
                &rot::rot6d_to_matrix_t(&d6)?,
                TOL_ROTATION,
            )?;
            self.cmp(
                &format!("{set}.quaternion_to_matrix"),
                &rot::quaternion_to_matrix_t(&q)?,
                TOL_ROTATION,
            )?;
            let ours_aa = rot::matrix_to_axis_angle_t(&m)?;
            let ours_qaa = rot::quaternion_to_axis_angle_t(&q)?;
            if set == "random" {
                self.cmp(&format!("{set}.matrix_to_quaternion"), &q, TOL_ROTATION)?;
                self.cmp(
                    &format!("{set}.matrix_to_axis_angle"),
                    &ours_aa,
                    TOL_ROTATION,
                )?;
                self.cmp(
                    &format!("{set}.quaternion_to_axis_angle"),
                    &ours_qaa,
                    TOL_ROTATION,
                )?;
            } else {
                // Near π the sign of the vector part is decided by differences that are ~0,
                // and near 0 the vector part carries ~1e-5 absolute error: compare the
                // rotations these represent.
                self.cmp_as_matrix(
                    &format!("{set}.matrix_to_quaternion"),
                    &q,
                    rot::quaternion_to_matrix_t,
                )?;
                self.cmp_as_matrix(
                    &format!("{set}.matrix_to_axis_angle"),
                    &ours_aa,
                    rot::axis_angle_to_matrix_t,
                )?;
                self.cmp_as_matrix(
                    &format!("{set}.quaternion_to_axis_angle"),
                    &ours_qaa,
                    rot::axis_angle_to_matrix_t,
                )?;
            }
        }
        let d6 = self.input("rot6d_unnormalized")?.clone();
        let m = rot::rot6d_to_matrix_t(&d6)?;
        let aa = rot::matrix_to_axis_angle_t(&m)?;
        let m2 = rot::axis_angle_to_matrix_t(&aa)?;
        self.cmp("unnormalized.rotation_6d_to_matrix", &m, TOL_ROTATION)?;
        self.cmp("unnormalized.matrix_to_axis_angle", &aa, TOL_ROTATION)?;
        self.cmp(
            "unnormalized.axis_angle_to_matrix_roundtrip",
            &m2,
            TOL_ROTATION,
        )?;
        self.cmp(
            "unnormalized.matrix_to_rotation_6d_roundtrip",
            &rot::matrix_to_rot6d_t(&m2)?,
            TOL_ROTATION,
        )
    }

    /// Compares two rotation representations through their matrices.
    fn cmp_as_matrix(
        &mut self,
        name: &str,
        ours: &Tensor,
        to_matrix: fn(&Tensor) -> candle_core::Result<Tensor>,
    ) -> Result<()> {
        let key = format!("output.{name}");
        if !self.fx.has(&key) {
            return Ok(());
        }
        let reference = to_matrix(self.fx.tensor(&key)?)?;
        let diff = max_abs_diff(&to_matrix(ours)?, &reference)?;
        self.out.push(Comparison {
            name: format!("{key} (as matrices)"),
            diff,
            tolerance: TOL_ROTATION,
            relative: false,
        });
        Ok(())
    }
}
