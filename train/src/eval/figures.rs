//! The motion-quality figures of `eval`: held-out spans of takes (with and without their
//! words) and other voices.

use std::path::PathBuf;

use anyhow::{Context, Result};
use mambatalk_model::data::beat2::Beat2;
use mambatalk_model::skeleton::{NUM_EXPRESSIONS, POSE_AA_DIMS};
use mambatalk_model::stream::session::SessionConfig;

use super::{EvalArgs, FigureRow};
use crate::checkpoint::Nets;

/// The motion-quality figures: the last `test_seconds` of each take (with its words too,
/// where `textgrid/<id>.TextGrid` exists), its ground truth, and every voice.
pub(super) fn figure_rows(
    args: &EvalArgs,
    nets: &Nets,
    sequences: &[mambatalk_model::data::beat2::Sequence],
    ds: &Beat2,
) -> Result<Vec<FigureRow>> {
    use mambatalk_model::data::textgrid::TextGrid;
    use mambatalk_model::quality::figures;
    use mambatalk_model::quality::frame_figures;
    use mambatalk_model::stream::session::Word;
    let session = SessionConfig {
        vocab: nets.model.config().vocab_map(),
        ..SessionConfig::default()
    };
    let mut rows = Vec::new();
    let frames = (args.test_seconds * 30.0).round() as usize;
    for seq in sequences {
        let n = seq.frames();
        let start = n.saturating_sub(frames);
        let (a0, a1) = (
            (start as u64 * 1600 / 3) as usize,
            ((n as u64 * 1600 / 3) as usize).min(seq.audio.len()),
        );
        let audio = &seq.audio[a0.min(a1)..a1];
        let gt = figures(
            &seq.poses_aa[start * POSE_AA_DIMS..n * POSE_AA_DIMS],
            &seq.expressions[start * NUM_EXPRESSIONS..n * NUM_EXPRESSIONS],
            audio,
        );
        let mut runs = vec![(false, Vec::new())];
        let tg = ds.textgrid_path(&seq.id);
        if tg.exists() {
            runs.push((
                true,
                Word::from_textgrid(
                    &TextGrid::read(&tg)?,
                    a0 as f64 / 16000.0,
                    a1 as f64 / 16000.0,
                ),
            ));
        }
        for (words, w) in runs {
            let out = nets.model.stream_clip(session.clone(), audio, &w)?;
            rows.push(FigureRow {
                clip: seq.id.clone(),
                words,
                figures: frame_figures(&out, audio),
                ground_truth: Some(gt.clone()),
            });
        }
    }
    if let Some(dir) = &args.voices {
        let mut wavs: Vec<PathBuf> = std::fs::read_dir(dir)
            .with_context(|| format!("reading {}", dir.display()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "wav"))
            .collect();
        wavs.sort();
        for wav in wavs {
            let audio = mambatalk_model::data::wav::read_wav_16k_mono(&wav)?;
            let out = nets.model.stream_clip(session.clone(), &audio, &[])?;
            let clip = wav
                .file_stem()
                .and_then(|s| s.to_str())
                .unwrap_or("voice")
                .to_string();
            rows.push(FigureRow {
                clip,
                words: false,
                figures: frame_figures(&out, &audio),
                ground_truth: None,
            });
        }
    }
    Ok(rows)
}
