//! Weight loading: safetensors files, official PyTorch `.bin` checkpoints, strict name checks.
//!
//! Modules are built from a candle [`VarBuilder`], so the same constructors serve inference
//! (weights from a file) and training (weights from a `VarMap`). For files, [`Weights::build`]
//! wraps the tensors in a tracking backend: every tensor a constructor asks for is checked by
//! name and shape, and after construction every tensor nobody asked for is reported. The result
//! is a strict load with errors that name the weight, the expected and the found shape.

use std::collections::{BTreeSet, HashMap};
use std::path::Path;
use std::sync::{Arc, Mutex};

use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::VarBuilder;
use candle_nn::var_builder::SimpleBackend;

use crate::error::{ModelError, Result};

/// Buffers that PyTorch stores but that no forward pass reads.
const IGNORED_SUFFIXES: &[&str] = &["num_batches_tracked"];

/// A named set of tensors, as read from a checkpoint.
#[derive(Clone, Debug, Default)]
pub struct Weights {
    tensors: HashMap<String, Tensor>,
}

impl Weights {
    /// Wraps an existing map of tensors.
    pub fn from_map(tensors: HashMap<String, Tensor>) -> Self {
        Self { tensors }
    }

    /// Reads every tensor of a safetensors file onto `device`.
    pub fn from_safetensors(path: impl AsRef<Path>, device: &Device) -> Result<Self> {
        let path = path.as_ref();
        let tensors =
            candle_core::safetensors::load(path, device).map_err(|e| ModelError::file(path, e))?;
        Ok(Self { tensors })
    }

    /// Reads every tensor of safetensors bytes (an embedded file) onto `device`; `name`
    /// labels errors.
    pub fn from_safetensors_bytes(bytes: &[u8], name: &str, device: &Device) -> Result<Self> {
        let tensors = candle_core::safetensors::load_buffer(bytes, device)
            .map_err(|e| ModelError::file(Path::new(name), e))?;
        Ok(Self { tensors })
    }

    /// Reads an official PyTorch checkpoint: a zip-pickle `{'model_state': state_dict}`
    /// (`torch.save` format of torch >= 1.6). One leading `module.` is stripped from every key
    /// that carries it (checkpoints saved from `DataParallel`). A file that is a plain
    /// state dict (no `model_state` entry) is read as is.
    pub fn from_pytorch(path: impl AsRef<Path>, device: &Device) -> Result<Self> {
        let path = path.as_ref();
        let read = |key: Option<&str>| candle_core::pickle::read_all_with_key(path, key);
        let pairs = match read(Some("model_state")) {
            Ok(pairs) if !pairs.is_empty() => pairs,
            Ok(_) | Err(_) => read(None).map_err(|e| ModelError::file(path, e))?,
        };
        if pairs.is_empty() {
            return Err(ModelError::file(
                path,
                "no tensors found (expected a `model_state` state dict)",
            ));
        }
        let mut tensors = HashMap::with_capacity(pairs.len());
        for (name, tensor) in pairs {
            let name = name
                .strip_prefix("module.")
                .map(str::to_owned)
                .unwrap_or(name);
            let tensor = tensor.to_device(device)?;
            tensors.insert(name, tensor);
        }
        Ok(Self { tensors })
    }

    /// Reads a checkpoint, choosing the format from the extension (`.safetensors`, or
    /// `.bin` / `.pt` / `.pth` for PyTorch).
    pub fn from_file(path: impl AsRef<Path>, device: &Device) -> Result<Self> {
        let path = path.as_ref();
        match path.extension().and_then(|e| e.to_str()) {
            Some("safetensors") => Self::from_safetensors(path, device),
            Some("bin" | "pt" | "pth") => Self::from_pytorch(path, device),
            _ => Err(ModelError::file(
                path,
                "unknown checkpoint extension (expected .safetensors, .bin, .pt or .pth)",
            )),
        }
    }

    /// Keeps only the tensors whose name starts with `prefix`, with the prefix removed.
    pub fn sub(&self, prefix: &str) -> Self {
        let tensors = self
            .tensors
            .iter()
            .filter_map(|(k, v)| k.strip_prefix(prefix).map(|k| (k.to_owned(), v.clone())))
            .collect();
        Self { tensors }
    }

    /// The tensor called `name`, if any.
    pub fn get(&self, name: &str) -> Option<&Tensor> {
        self.tensors.get(name)
    }

    /// Adds or replaces one tensor.
    pub fn insert(&mut self, name: impl Into<String>, tensor: Tensor) {
        self.tensors.insert(name.into(), tensor);
    }

    /// Tensor names, sorted.
    pub fn names(&self) -> Vec<String> {
        let mut names: Vec<_> = self.tensors.keys().cloned().collect();
        names.sort();
        names
    }

    /// Number of tensors.
    pub fn len(&self) -> usize {
        self.tensors.len()
    }

    /// True when there are no tensors.
    pub fn is_empty(&self) -> bool {
        self.tensors.is_empty()
    }

    /// Builds a module strictly: `build` receives a [`VarBuilder`] over these tensors
    /// (converted to `dtype` on `device`); a missing tensor, a shape mismatch or a tensor that
    /// `build` never asked for is an error naming it.
    pub fn build<M>(
        &self,
        dtype: DType,
        device: &Device,
        build: impl FnOnce(VarBuilder) -> candle_core::Result<M>,
    ) -> Result<M> {
        let backend = Tracking {
            tensors: self.tensors.clone(),
            used: Arc::new(Mutex::new(BTreeSet::new())),
            failure: Arc::new(Mutex::new(None)),
        };
        let used = backend.used.clone();
        let failure = backend.failure.clone();
        let vb = VarBuilder::from_backend(Box::new(backend), dtype, device.clone());
        let built = build(vb);
        let recorded = failure.lock().map(|mut f| f.take()).unwrap_or(None);
        let module = match (built, recorded) {
            (Ok(m), None) => m,
            (_, Some(err)) => return Err(err),
            (Err(e), None) => return Err(e.into()),
        };
        let used = used.lock().map(|u| u.clone()).unwrap_or_default();
        let mut unexpected: Vec<String> = self
            .tensors
            .keys()
            .filter(|k| !used.contains(*k) && !IGNORED_SUFFIXES.iter().any(|s| k.ends_with(s)))
            .cloned()
            .collect();
        if !unexpected.is_empty() {
            unexpected.sort();
            let count = unexpected.len();
            unexpected.truncate(20);
            return Err(ModelError::UnexpectedWeights {
                count,
                shown: unexpected,
            });
        }
        Ok(module)
    }
}

/// A [`SimpleBackend`] that records which tensors were read and the first failure.
struct Tracking {
    tensors: HashMap<String, Tensor>,
    used: Arc<Mutex<BTreeSet<String>>>,
    failure: Arc<Mutex<Option<ModelError>>>,
}

impl Tracking {
    fn record(&self, err: ModelError) -> candle_core::Error {
        let msg = err.to_string();
        if let Ok(mut slot) = self.failure.lock() {
            slot.get_or_insert(err);
        }
        candle_core::Error::Msg(msg)
    }

    fn mark(&self, name: &str) {
        if let Ok(mut used) = self.used.lock() {
            used.insert(name.to_owned());
        }
    }
}

impl SimpleBackend for Tracking {
    fn get(
        &self,
        s: Shape,
        name: &str,
        _h: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let Some(t) = self.tensors.get(name) else {
            return Err(self.record(ModelError::MissingWeight {
                name: name.to_owned(),
                expected: s.dims().to_vec(),
            }));
        };
        if t.shape() != &s {
            return Err(self.record(ModelError::ShapeMismatch {
                name: name.to_owned(),
                expected: s.dims().to_vec(),
                found: t.dims().to_vec(),
            }));
        }
        self.mark(name);
        t.to_dtype(dtype)?.to_device(dev)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        let Some(t) = self.tensors.get(name) else {
            return Err(self.record(ModelError::MissingWeight {
                name: name.to_owned(),
                expected: vec![],
            }));
        };
        self.mark(name);
        t.to_dtype(dtype)?.to_device(dev)
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.tensors.contains_key(name)
    }
}

/// A [`VarBuilder`] of deterministic pseudo-random weights: every tensor follows its
/// parameter's init hint (uniform / normal / constant), drawn from a generator seeded by
/// `seed` and the tensor's name, so the same model is rebuilt bit for bit. Useful for tests
/// and benchmarks of untrained models.
pub fn seeded_var_builder(seed: u64, dtype: DType, device: &Device) -> VarBuilder<'static> {
    VarBuilder::from_backend(Box::new(Seeded { seed }), dtype, device.clone())
}

struct Seeded {
    seed: u64,
}

/// SplitMix64: small, fast, and good enough for weight initialisation.
struct SplitMix(u64);

impl SplitMix {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    fn normal(&mut self) -> f64 {
        let u1 = self.next_f64().max(1e-300);
        let u2 = self.next_f64();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
}

impl SimpleBackend for Seeded {
    fn get(
        &self,
        s: Shape,
        name: &str,
        h: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let mut hash = self.seed ^ 0xCBF2_9CE4_8422_2325;
        for b in name.bytes() {
            hash = (hash ^ b as u64).wrapping_mul(0x0100_0000_01B3);
        }
        let mut rng = SplitMix(hash);
        let n = s.elem_count();
        let data: Vec<f32> = match h {
            candle_nn::Init::Const(c) => vec![c as f32; n],
            candle_nn::Init::Uniform { lo, up } => (0..n)
                .map(|_| (lo + (up - lo) * rng.next_f64()) as f32)
                .collect(),
            candle_nn::Init::Randn { mean, stdev } => (0..n)
                .map(|_| (mean + stdev * rng.normal()) as f32)
                .collect(),
            candle_nn::Init::Kaiming { .. } => {
                let fan_in = s.dims().iter().skip(1).product::<usize>().max(1) as f64;
                let bound = (3.0 / fan_in).sqrt();
                (0..n)
                    .map(|_| (bound * (2.0 * rng.next_f64() - 1.0)) as f32)
                    .collect()
            }
        };
        Tensor::from_vec(data, s, dev)?.to_dtype(dtype)
    }

    fn get_unchecked(
        &self,
        name: &str,
        _dtype: DType,
        _dev: &Device,
    ) -> candle_core::Result<Tensor> {
        candle_core::bail!("seeded weights have no shape for `{name}`")
    }

    fn contains_tensor(&self, _name: &str) -> bool {
        false
    }
}
