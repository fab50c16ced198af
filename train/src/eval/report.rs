//! The evaluation report as Markdown tables.

use super::Report;

impl Report {
    /// The report as Markdown tables.
    pub fn markdown(&self) -> String {
        let mut s = String::new();
        s.push_str(&format!(
            "Held out: the last {} s of each take.\n\n",
            self.val_seconds
        ));
        s.push_str("| part | rotation error (deg / joint) | expression MSE | codes used |\n| --- | --- | --- | --- |\n");
        for r in &self.reconstruction {
            let e = r.expression_mse.map_or("".into(), |e| format!("{e:.4}"));
            s.push_str(&format!(
                "| {} | {:.2} | {e} | {} |\n",
                r.part, r.rotation_error_deg, r.codes_used
            ));
        }
        s.push_str("\n| take | frames (speech) | jaw-envelope r (GT r) | mean speed m/s (GT) | ratio | upper speed speech / silence (GT) | longest frozen speech |\n| --- | --- | --- | --- | --- | --- | --- |\n");
        for g in &self.generation {
            let silence = g
                .upper_speed_silence
                .map_or("n/a".into(), |v| format!("{v:.3}"));
            let silence_gt = g
                .upper_speed_silence_gt
                .map_or("n/a".into(), |v| format!("{v:.3}"));
            s.push_str(&format!(
                "| {} | {} ({}) | {:.2} ({:.2}) | {:.3} ({:.3}) | {:.2} | {:.3} / {silence} ({:.3} / {silence_gt}) | {:.2} s |\n",
                g.id, g.frames, g.speech_frames, g.jaw_envelope_r, g.jaw_envelope_r_gt, g.mean_speed, g.mean_speed_gt, g.speed_ratio, g.upper_speed_speech, g.upper_speed_speech_gt, g.longest_frozen_speech_s
            ));
        }
        s.push_str(&format!(
            "\nMotion-quality figures (takes: the last {} s; voices: whole clips):\n\n",
            self.test_seconds
        ));
        s.push_str("| clip | words | jaw_r | frozen | snap | upper_speed | jaw_std | expr_std |\n| --- | --- | --- | --- | --- | --- | --- | --- |\n");
        let row =
            |s: &mut String, clip: &str, words: &str, f: &mambatalk_model::quality::Figures| {
                s.push_str(&format!(
                    "| {clip} | {words} | {:.3} | {:.3} | {:.3} | {:.3} | {:.4} | {:.3} |\n",
                    f.jaw_r, f.frozen, f.snap, f.upper_speed, f.jaw_std, f.expr_std
                ));
            };
        for r in &self.figures {
            if let Some(gt) = r.ground_truth.as_ref().filter(|_| !r.words) {
                row(&mut s, &r.clip, "ground truth", gt);
            }
            row(
                &mut s,
                &r.clip,
                if r.words { "yes" } else { "no" },
                &r.figures,
            );
        }
        let q = &self.silence;
        s.push_str(&format!(
            "\nSilence ({} s of zeros): mean speed {:.4} m/s (upper body {:.4}), GT silent-frame mean {:.4} m/s, calm (< 2x): {}, finite: {}\n",
            q.seconds, q.mean_speed, q.upper_speed, q.gt_silent_mean_speed, q.calm, q.finite
        ));
        s
    }
}
