//! Random inputs of one official 64-frame generator window, shared by the benches and the
//! examples that time the window (`#[path]`-included: not a target of its own).

use candle_core::{DType, Device, Result, Tensor};

/// `[audio, words, speakers, motion, mask]` for `batch` windows: audio `[batch, 34112, 3]`
/// and motion `[batch, 64, 337]` standard normal, words 0, speaker 1, and the mask hiding
/// all but the first 4 seed frames.
pub(crate) fn window_inputs(batch: usize, dev: &Device) -> Result<[Tensor; 5]> {
    let audio = Tensor::randn(0f32, 1.0, (batch, 34112, 3), dev)?;
    let words = Tensor::zeros((batch, 64), DType::U32, dev)?;
    let speakers = Tensor::ones((batch, 64), DType::U32, dev)?;
    let motion = Tensor::randn(0f32, 1.0, (batch, 64, 337), dev)?;
    let mut m = vec![1f32; 64 * 337];
    m[..4 * 337].fill(0.0);
    let mask = Tensor::from_vec(m, (1, 64, 337), dev)?.repeat((batch, 1, 1))?;
    Ok([audio, words, speakers, motion, mask])
}
