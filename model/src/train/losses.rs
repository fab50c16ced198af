//! Loss functions of both training stages (kkakkkka/MambaTalk@b3c30e4c2284c13e0672f17e3a5f4cdc02abba55: `train` of ae_trainer.py,
//! aeface_trainer.py, aelowerfoot_trainer.py, aelower_trainer.py; mambatalk_trainer.py `_g_training`), all differentiable in
//! candle ops, and the codebook usage report.
//!
//! Stage 1 (one per network, summed; the networks share no parameter, so one optimiser over
//! all of them equals five separate ones):
//! * upper, hands (`ae`): `geo(R, R*) + L1(vel R) + L1(acc R) + embedding_loss`;
//! * face (`aeface`): `geo(jaw) + MSE(vel jaw R) + MSE(acc jaw R) + MSE(expr) +
//!   MSE(vel expr) + MSE(acc expr) + embedding_loss`;
//! * lower (`aelowerfoot`): `geo(legs) + MSE(contacts) + L1(vel R) + L1(acc R) + embedding_loss`
//!   (the translation outputs are unsupervised, as in the reference);
//! * global-motion autoencoder (`aelower`): `MSE(contacts) + L1(v_x) + L1(v_z) +
//!   5 L1(vel v) + 5 L1(acc v) + 5 L1(vel p) + 5 L1(acc p) + L1(p, trans)` with `p` the translation
//!   integrated from the predicted velocities (forward Euler from the window's first ground-truth
//!   position, height from channel 55).
//!
//! Not implemented: every SMPL-X vertex and joint term (the `ae` / `aeface` vertex MSEs and
//! their velocities, `aelowerfoot`'s joint MSE and its masked foot-velocity term, `aelower`'s
//! vertex terms and masked foot velocity). They need a differentiable SMPL-X body model
//! (blend shapes, skinning) that this crate does not have.
//!
//! Stage 2: per pass, `latent_weight * MSE(rec_X, lat_X)` for the four parts plus
//! `w_X * NLL(log_softmax(cls_X), idx_X)` ([`generator_pass`]).
//!
//! `geo` is the mean geodesic angle `acos(clamp((tr(R R*^T) - 1) / 2, -1 + 1e-6, 1 - 1e-6))`;
//! velocity is the first difference over frames and acceleration `x[t+1] + x[t-1] - 2 x[t]`.

use candle_core::{CpuStorage, CustomOp1, D, Layout, Result, Shape, Tensor};

use crate::generator::GeneratorOutput;
use crate::rotation::rot6d_to_matrix_diff;
use crate::skeleton::{NUM_EXPRESSIONS, Part};

/// Frame period of the velocity targets (s).
pub const DT: f64 = 1.0 / 30.0;

/// One weighted loss term.
#[derive(Clone, Debug)]
pub struct Term {
    /// `network.term`, e.g. `upper.geo` or `seeded.nll_hands`.
    pub name: String,
    /// Its weight in the total.
    pub weight: f64,
    /// The unweighted scalar.
    pub value: Tensor,
}

/// A sum of weighted scalar terms.
#[derive(Clone, Debug, Default)]
pub struct LossTerms {
    pub terms: Vec<Term>,
}

impl LossTerms {
    /// Adds `weight * value` (terms of weight 0 are kept out of the graph but still reported).
    pub fn push(&mut self, name: impl Into<String>, weight: f64, value: Tensor) {
        self.terms.push(Term {
            name: name.into(),
            weight,
            value,
        });
    }

    /// Appends `other`'s terms with `prefix.` before their names and their weights scaled.
    pub fn extend_scaled(&mut self, prefix: &str, scale: f64, other: LossTerms) {
        for t in other.terms {
            self.terms.push(Term {
                name: format!("{prefix}.{}", t.name),
                weight: t.weight * scale,
                value: t.value,
            });
        }
    }

    /// `sum(weight * value)` over the terms of non-zero weight, scalar.
    pub fn total(&self) -> Result<Tensor> {
        let mut total: Option<Tensor> = None;
        for t in self.terms.iter().filter(|t| t.weight != 0.0) {
            let w = (&t.value * t.weight)?;
            total = Some(match total {
                Some(s) => (s + w)?,
                None => w,
            });
        }
        match total {
            Some(t) => Ok(t),
            None => candle_core::bail!("a loss without terms"),
        }
    }

    /// `(name, weight * value)` of every term.
    pub fn values(&self) -> Result<Vec<(String, f32)>> {
        self.terms
            .iter()
            .map(|t| {
                Ok((
                    t.name.clone(),
                    t.value.to_scalar::<f32>()? * t.weight as f32,
                ))
            })
            .collect()
    }
}

/// Elementwise `acos` with its derivative `-1 / sqrt(1 - x^2)` (candle has no acos).
struct Acos;

impl CustomOp1 for Acos {
    fn name(&self) -> &'static str {
        "acos"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let Some((start, end)) = layout.contiguous_offsets() else {
            candle_core::bail!("acos needs a contiguous input")
        };
        let out = match storage {
            CpuStorage::F32(v) => CpuStorage::F32(v[start..end].iter().map(|x| x.acos()).collect()),
            CpuStorage::F64(v) => CpuStorage::F64(v[start..end].iter().map(|x| x.acos()).collect()),
            _ => candle_core::bail!("acos supports f32 and f64"),
        };
        Ok((out, layout.shape().clone()))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        let d = ((arg.sqr()?.neg()? + 1.0)?.sqrt()?.recip()?.neg())?;
        Ok(Some((grad_res * d)?))
    }
}

/// Differentiable elementwise arc cosine (inputs in `[-1, 1]`).
pub fn acos(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1(Acos)
}

/// Mean absolute error.
pub fn l1(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    (a - b)?.abs()?.mean_all()
}

/// Mean squared error.
pub fn mse(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    (a - b)?.sqr()?.mean_all()
}

/// First difference over frames (dim 1): `x[:, 1:] - x[:, :-1]`.
pub fn velocity(x: &Tensor) -> Result<Tensor> {
    let t = x.dim(1)?;
    x.narrow(1, 1, t - 1)? - x.narrow(1, 0, t - 1)?
}

/// Second difference over frames (dim 1): `x[:, 2:] + x[:, :-2] - 2 x[:, 1:-1]`.
pub fn acceleration(x: &Tensor) -> Result<Tensor> {
    let t = x.dim(1)?;
    (x.narrow(1, 2, t - 2)? + x.narrow(1, 0, t - 2)?)? - (x.narrow(1, 1, t - 2)? * 2.0)?
}

/// `[B, T, 6 J]` 6D rotations -> `[B, T, J, 3, 3]` matrices (Gram-Schmidt, differentiable).
pub fn rotation_matrices(six: &Tensor) -> Result<Tensor> {
    let (b, t, c) = six.dims3()?;
    rot6d_to_matrix_diff(&six.reshape((b, t, c / 6, 6))?)
}

/// Mean geodesic angle between rotation matrices `[..., 3, 3]`.
pub fn geodesic(r: &Tensor, r_gt: &Tensor) -> Result<Tensor> {
    let n = r.rank();
    let trace = (r * r_gt)?.sum(n - 1)?.sum(n - 2)?;
    let cos = ((trace - 1.0)? * 0.5)?.clamp(-1.0 + 1e-6, 1.0 - 1e-6)?;
    acos(&cos)?.mean_all()
}

/// The rotation terms of one part: `geo`, then the velocity and acceleration of the matrices
/// (L1, or MSE when `squared`).
fn rotation_terms(terms: &mut LossTerms, rec6: &Tensor, gt6: &Tensor, squared: bool) -> Result<()> {
    let r = rotation_matrices(rec6)?;
    let r_gt = rotation_matrices(gt6)?;
    let dist = if squared { mse } else { l1 };
    terms.push("geo", 1.0, geodesic(&r, &r_gt)?);
    terms.push("vel", 1.0, dist(&velocity(&r)?, &velocity(&r_gt)?)?);
    terms.push("acc", 1.0, dist(&acceleration(&r)?, &acceleration(&r_gt)?)?);
    Ok(())
}

/// The stage-1 loss of one part's VQ-VAE from its reconstruction `rec [B, T, dims]`, the
/// ground truth `gt` and the quantizer's `embedding_loss` (codebook + commitment).
pub fn part_vq_loss(
    part: Part,
    rec: &Tensor,
    gt: &Tensor,
    embedding_loss: &Tensor,
) -> Result<LossTerms> {
    let mut terms = LossTerms::default();
    match part {
        Part::Face => {
            rotation_terms(
                &mut terms,
                &rec.narrow(2, 0, 6)?,
                &gt.narrow(2, 0, 6)?,
                true,
            )?;
            let (e, e_gt) = (
                rec.narrow(2, 6, NUM_EXPRESSIONS)?,
                gt.narrow(2, 6, NUM_EXPRESSIONS)?,
            );
            terms.push("expr", 1.0, mse(&e, &e_gt)?);
            terms.push("expr_vel", 1.0, mse(&velocity(&e)?, &velocity(&e_gt)?)?);
            terms.push(
                "expr_acc",
                1.0,
                mse(&acceleration(&e)?, &acceleration(&e_gt)?)?,
            );
        }
        Part::Upper | Part::Hands => rotation_terms(&mut terms, rec, gt, false)?,
        Part::Lower => {
            rotation_terms(
                &mut terms,
                &rec.narrow(2, 0, 54)?,
                &gt.narrow(2, 0, 54)?,
                false,
            )?;
            terms.push(
                "contact",
                1.0,
                mse(&rec.narrow(2, 57, 4)?, &gt.narrow(2, 57, 4)?)?,
            );
        }
    }
    terms.push("embedding", 1.0, embedding_loss.clone());
    Ok(terms)
}

/// `estimate_linear_velocity` over frames (dim 1) of `x [B, T, C]`: forward difference at
/// the first frame, central inside, backward at the last (`T >= 2`).
pub fn linear_velocity(x: &Tensor, dt: f64) -> Result<Tensor> {
    let t = x.dim(1)?;
    let first = ((x.narrow(1, 1, 1)? - x.narrow(1, 0, 1)?)? / dt)?;
    let last = ((x.narrow(1, t - 1, 1)? - x.narrow(1, t - 2, 1)?)? / dt)?;
    if t == 2 {
        return Tensor::cat(&[first, last], 1);
    }
    let mid = ((x.narrow(1, 2, t - 2)? - x.narrow(1, 0, t - 2)?)? / (2.0 * dt))?;
    Tensor::cat(&[first, mid, last], 1)
}

/// Forward Euler with the previous frame's velocity: `p[0] = init`, `p[t] = p[t-1] + v[t-1] dt`
/// for `v [B, T, C]`, `init [B, 1, C]`.
pub fn integrate(v: &Tensor, init: &Tensor, dt: f64) -> Result<Tensor> {
    let (b, t, c) = v.dims3()?;
    let csum = (v.narrow(1, 0, t - 1)?.cumsum(1)? * dt)?;
    let steps = Tensor::cat(
        &[&Tensor::zeros((b, 1, c), v.dtype(), v.device())?, &csum],
        1,
    )?;
    steps.broadcast_add(init)
}

/// The global-motion autoencoder's loss from its output `out [B, T, 61]` (`[54]` x velocity
/// (m/s), `[55]` height (m), `[56]` z velocity, `[57:61]` contacts) and the ground-truth
/// translation `trans [B, T, 3]` and contacts `[B, T, 4]`.
pub fn global_vae_loss(out: &Tensor, trans: &Tensor, contacts: &Tensor) -> Result<LossTerms> {
    let mut terms = LossTerms::default();
    terms.push("contact", 1.0, mse(&out.narrow(2, 57, 4)?, contacts)?);
    let (vx, vz) = (out.narrow(2, 54, 1)?, out.narrow(2, 56, 1)?);
    let vx_gt = linear_velocity(&trans.narrow(2, 0, 1)?, DT)?;
    let vz_gt = linear_velocity(&trans.narrow(2, 2, 1)?, DT)?;
    terms.push("vel_x", 1.0, l1(&vx, &vx_gt)?);
    terms.push("vel_z", 1.0, l1(&vz, &vz_gt)?);
    let v = Tensor::cat(&[&vx, &vz], 2)?;
    let v_gt = Tensor::cat(&[&vx_gt, &vz_gt], 2)?;
    terms.push("vel_vel", 5.0, l1(&velocity(&v)?, &velocity(&v_gt)?)?);
    terms.push(
        "vel_acc",
        5.0,
        l1(&acceleration(&v)?, &acceleration(&v_gt)?)?,
    );
    let init = |c: usize| trans.narrow(1, 0, 1)?.narrow(2, c, 1);
    let px = integrate(&vx, &init(0)?, DT)?;
    let pz = integrate(&vz, &init(2)?, DT)?;
    let p = Tensor::cat(&[&px, &out.narrow(2, 55, 1)?, &pz], 2)?;
    terms.push("pos_vel", 5.0, l1(&velocity(&p)?, &velocity(trans)?)?);
    terms.push(
        "pos_acc",
        5.0,
        l1(&acceleration(&p)?, &acceleration(trans)?)?,
    );
    terms.push("pos", 1.0, l1(&p, trans)?);
    Ok(terms)
}

/// Stage-2 targets of one part: the frozen VQ's codes and their codebook vectors.
#[derive(Clone, Debug)]
pub struct PartTargets {
    /// `[B, T]` u32 code indices (`map2index`).
    pub index: Tensor,
    /// `[B, T, K]` codebook vectors of those codes (`map2latent`), detached.
    pub latent: Tensor,
}

/// `NLLLoss(log_softmax(logits))` over every frame: `logits [B, T, K]`, `index [B, T]`.
pub fn code_nll(logits: &Tensor, index: &Tensor) -> Result<Tensor> {
    let (b, t, k) = logits.dims3()?;
    let logp = candle_nn::ops::log_softmax(&logits.reshape((b * t, k))?, D::Minus1)?;
    candle_nn::loss::nll(&logp, &index.flatten_all()?)
}

/// One generator pass: `latent_weight * MSE(rec_X, lat_X) + cls_weights[X] * NLL(cls_X,
/// idx_X)` for X in face, upper, hands, lower (the order of `targets` and `cls_weights`).
pub fn generator_pass(
    out: &GeneratorOutput,
    targets: &[PartTargets; 4],
    latent_weight: f64,
    cls_weights: [f64; 4],
) -> Result<LossTerms> {
    let mut terms = LossTerms::default();
    let outputs = [
        (&out.rec_face, &out.cls_face),
        (&out.rec_upper, &out.cls_upper),
        (&out.rec_hands, &out.cls_hands),
        (&out.rec_lower, &out.cls_lower),
    ];
    for (k, part) in Part::ALL.iter().enumerate() {
        let (rec, cls) = outputs[k];
        terms.push(
            format!("latent_{}", part.name()),
            latent_weight,
            mse(rec, &targets[k].latent)?,
        );
        terms.push(
            format!("nll_{}", part.name()),
            cls_weights[k],
            code_nll(cls, &targets[k].index)?,
        );
    }
    Ok(terms)
}

/// The jaw term: `MSE(jaw, jaw(truth)) / var(jaw(truth))` for a predicted jaw `[B, T, 6]`
/// (6D rotation of joint 22), the truth's jaw being the first six values of its face vectors
/// `[B, T, 106]` and its variance that of each component about its mean over the batch's
/// frames, averaged (the truth detached): about `1 - R²` of the predicted jaw.
pub fn jaw_loss(jaw: &Tensor, truth: &Tensor) -> Result<Tensor> {
    let want = truth.narrow(D::Minus1, 0, 6)?.detach();
    let (b, t, _) = want.dims3()?;
    let var = want
        .broadcast_sub(&want.reshape((b * t, 6))?.mean_keepdim(0)?.unsqueeze(0)?)?
        .sqr()?
        .mean_all()?
        .affine(1.0, 1e-8)?;
    mse(jaw, &want)?.broadcast_div(&var)
}

/// Code usage of one quantizer over many batches.
#[derive(Clone, Debug, PartialEq)]
pub struct CodebookUsage {
    /// Times each code was chosen.
    pub counts: Vec<u64>,
}

impl CodebookUsage {
    /// No codes seen yet, for a codebook of `codes` entries.
    pub fn new(codes: usize) -> Self {
        Self {
            counts: vec![0; codes],
        }
    }

    /// Counts the code indices of `indices` (any shape, u32).
    pub fn add(&mut self, indices: &Tensor) -> Result<()> {
        for i in indices.flatten_all()?.to_vec1::<u32>()? {
            if let Some(c) = self.counts.get_mut(i as usize) {
                *c += 1;
            }
        }
        Ok(())
    }

    /// Frames counted.
    pub fn total(&self) -> u64 {
        self.counts.iter().sum()
    }

    /// Codes chosen at least once.
    pub fn used(&self) -> usize {
        self.counts.iter().filter(|&&c| c > 0).count()
    }

    /// Codes never chosen.
    pub fn dead(&self) -> usize {
        self.counts.len() - self.used()
    }

    /// `exp(entropy)` of the usage distribution (the reference's perplexity, over everything
    /// counted): 1 when one code is used, the codebook size when all are used equally.
    pub fn perplexity(&self) -> f64 {
        let n = self.total() as f64;
        if n == 0.0 {
            return 0.0;
        }
        let h: f64 = self
            .counts
            .iter()
            .filter(|&&c| c > 0)
            .map(|&c| c as f64 / n)
            .map(|p| -p * p.ln())
            .sum();
        h.exp()
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use candle_core::{Device, Var};

    use super::*;

    #[test]
    fn acos_value_and_gradient() {
        let x = Var::new(&[0.3f32, -0.7, 0.0], &Device::Cpu).unwrap();
        let y = acos(x.as_tensor()).unwrap();
        let v = y.to_vec1::<f32>().unwrap();
        for (a, b) in v.iter().zip([0.3f32.acos(), (-0.7f32).acos(), 0f32.acos()]) {
            assert!((a - b).abs() < 1e-6);
        }
        let g = y.sum_all().unwrap().backward().unwrap();
        let gv = g.get(x.as_tensor()).unwrap().to_vec1::<f32>().unwrap();
        for (a, x) in gv.iter().zip([0.3f32, -0.7, 0.0]) {
            assert!((a + 1.0 / (1.0 - x * x).sqrt()).abs() < 1e-5);
        }
    }

    #[test]
    fn geodesic_of_a_known_rotation() {
        let dev = Device::Cpu;
        // Rotation by 0.5 rad about z versus identity, 6D = first two rows.
        let (c, s) = (0.5f32.cos(), 0.5f32.sin());
        let rec = Tensor::new(&[[[c, -s, 0.0, s, c, 0.0]]], &dev).unwrap();
        let gt = Tensor::new(&[[[1f32, 0.0, 0.0, 0.0, 1.0, 0.0]]], &dev).unwrap();
        let g = geodesic(
            &rotation_matrices(&rec).unwrap(),
            &rotation_matrices(&gt).unwrap(),
        )
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
        assert!((g - 0.5).abs() < 1e-4, "{g}");
    }

    #[test]
    fn velocity_targets_and_integration() {
        let dev = Device::Cpu;
        let x = Tensor::new(&[[[0f32], [1.0], [4.0], [9.0]]], &dev).unwrap();
        let v = linear_velocity(&x, 1.0)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert_eq!(v, vec![1.0, 2.0, 4.0, 5.0]);
        let p = integrate(
            &Tensor::new(&[[[1f32], [2.0], [3.0], [4.0]]], &dev).unwrap(),
            &Tensor::new(&[[[10f32]]], &dev).unwrap(),
            0.5,
        )
        .unwrap();
        assert_eq!(
            p.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            vec![10.0, 10.5, 11.5, 13.0]
        );
        let a = acceleration(&x)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert_eq!(a, vec![2.0, 2.0]);
    }

    #[test]
    fn usage_counts() {
        let mut u = CodebookUsage::new(4);
        u.add(&Tensor::new(&[0u32, 0, 1, 1], &Device::Cpu).unwrap())
            .unwrap();
        assert_eq!((u.used(), u.dead()), (2, 2));
        assert!((u.perplexity() - 2.0).abs() < 1e-9);
    }
}
