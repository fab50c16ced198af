//! Dimensions, parameter count, multiply-adds per frame and state per session of the default
//! `stream` model.
//! `cargo run --release -p mambatalk-model --example stream_stats`
use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};
use mambatalk_model::config::ModelConfig;
use mambatalk_model::stream::session::StreamModel;

fn main() -> anyhow::Result<()> {
    let cfg = ModelConfig::default_stream();
    let varmap = VarMap::new();
    let model = StreamModel::from_var_builder(
        cfg.clone(),
        VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu),
    )?;
    let data = varmap
        .data()
        .lock()
        .map_err(|_| anyhow::anyhow!("poisoned var map"))?;
    let mut total = 0usize;
    let mut per_frame_macs = 0usize;
    let mut groups: std::collections::BTreeMap<String, usize> = Default::default();
    for (name, var) in data.iter() {
        let n = var.elem_count();
        total += n;
        *groups
            .entry(name.split('.').take(2).collect::<Vec<_>>().join("."))
            .or_default() += n;
        // Weights used once per frame at inference: every matrix except embedding tables,
        // codebooks (lookups), the part VQ encoders (training only) and norm/bias vectors.
        let lookup = name.contains("text_pre_encoder")
            || name.contains("speaker_encoder")
            || name.contains("quantizer")
            || name.contains("learnable_query")
            || name.ends_with(".pe");
        let training_only = [
            "face.encoder",
            "upper.encoder",
            "hands.encoder",
            "lower.encoder",
        ]
        .iter()
        .any(|p| name.starts_with(p))
            || name.contains("face_q_self_attn");
        if var.rank() >= 2 && !lookup && !training_only {
            per_frame_macs += n;
        }
    }
    // Attention over the window: scores and values, per layer, per frame.
    let g = &cfg.generator;
    let window = g.stream.as_ref().map_or(0, |s| s.window);
    let attention_layers = 2 + 8 * 2 + 3; // GlobalScan self-attention x2, decoder self+cross x8, MambaModels x3
    per_frame_macs += attention_layers * 2 * window * g.hidden_size;
    println!(
        "stream model: hidden {} audio_f {} motion_f {} codebook {} window {} look-ahead {} frames",
        g.hidden_size,
        g.audio_f,
        g.motion_f,
        g.vae_codebook_size,
        window,
        model.latency().0
    );
    println!("parameters: {total} ({:.2} M)", total as f64 / 1e6);
    for (k, v) in &groups {
        println!("  {k:<40} {v}");
    }
    println!(
        "multiply-adds per frame: {per_frame_macs} ({:.1} MFLOP per frame)",
        2.0 * per_frame_macs as f64 / 1e6
    );
    println!("declared latency: {:.1} ms", model.latency_ms());
    drop(data);
    let mut session =
        mambatalk_model::stream::session::StreamSession::new(&model, Default::default())?;
    session.push_pcm(&vec![0f32; 16000])?;
    println!(
        "state per session: {} bytes (StreamSession::state_bytes, after 1 s)",
        session.state_bytes()
    );
    Ok(())
}
