//! What `eval` measures: VQ-VAE reconstruction, generation from held-out audio and the idle
//! test (module docs of [`super`]).

use anyhow::{Result, bail};
use candle_core::{Device, Tensor};
use mambatalk_model::data::beat2::Sequence;
use mambatalk_model::kinematics::Skeleton;
use mambatalk_model::quality::frame_rms;
use mambatalk_model::rotation::rot6d_to_matrix;
use mambatalk_model::skeleton::{JAW, NUM_EXPRESSIONS, POSE_AA_DIMS, Part, UPPER_JOINTS};

use super::stats::{
    generate, geodesic_deg, joint_speeds, mean, norm3, pearson, percentile, six, sustained_speech,
};
use super::{Generation, Reconstruction, Silence};
use crate::checkpoint::Nets;

/// Per part: the VQ-VAE's reconstruction error on the held-out span of every take.
pub(super) fn reconstruction(
    nets: &Nets,
    sequences: &[Sequence],
    val_frames: usize,
    dev: &Device,
) -> Result<Vec<Reconstruction>> {
    let mut reconstruction = Vec::new();
    for part in Part::ALL {
        let vq = nets.vq.part(part);
        let (mut angle_sum, mut angle_n, mut expr_sum, mut expr_n) = (0f64, 0usize, 0f64, 0usize);
        let mut used = std::collections::BTreeSet::new();
        for seq in sequences {
            let n = seq.frames();
            let range = n.saturating_sub(val_frames)..n;
            let dims = part.vq_dims();
            let gt = seq.part(part, range.clone());
            let x = Tensor::from_vec(gt.clone(), (1, range.len(), dims), dev)?;
            let out = vq.forward(&x)?;
            for i in vq.map2index(&x)?.flatten_all()?.to_vec1::<u32>()? {
                used.insert(i);
            }
            let rec = out.rec_pose.flatten_all()?.to_vec1::<f32>()?;
            let joints = match part {
                Part::Face => 1,
                Part::Lower => 9,
                _ => dims / 6,
            };
            for (r, g) in rec.chunks_exact(dims).zip(gt.chunks_exact(dims)) {
                for j in 0..joints {
                    angle_sum += geodesic_deg(
                        &rot6d_to_matrix(six(&r[6 * j..])),
                        &rot6d_to_matrix(six(&g[6 * j..])),
                    );
                    angle_n += 1;
                }
                if part == Part::Face {
                    expr_sum += r[6..6 + NUM_EXPRESSIONS]
                        .iter()
                        .zip(&g[6..6 + NUM_EXPRESSIONS])
                        .map(|(a, b)| ((a - b) as f64).powi(2))
                        .sum::<f64>();
                    expr_n += NUM_EXPRESSIONS;
                }
            }
        }
        reconstruction.push(Reconstruction {
            part: part.name(),
            rotation_error_deg: angle_sum / angle_n.max(1) as f64,
            expression_mse: (part == Part::Face).then(|| expr_sum / expr_n.max(1) as f64),
            codes_used: used.len(),
        });
    }

    Ok(reconstruction)
}

/// Ground-truth joint speeds of the silence frames of a take: `speeds` of every frame,
/// `env` its amplitude envelope.
fn silent_speeds(speeds: &[f64], env: &[f64]) -> Vec<f64> {
    let threshold = 0.1 * percentile(env, 0.95);
    let speech = sustained_speech(env, threshold);
    (1..speeds.len().min(speech.len()))
        .filter(|&t| !speech[t])
        .map(|t| speeds[t])
        .collect()
}

/// The generator on the held-out span of `seq`'s audio against its ground truth, and the
/// ground truth's silent-frame speeds over the whole take.
fn generation_of(
    nets: &Nets,
    skeleton: &Skeleton,
    seq: &Sequence,
    val_frames: usize,
) -> Result<(Generation, Vec<f64>)> {
    let n = seq.frames();
    let start = n.saturating_sub(val_frames);
    let env_all = frame_rms(&seq.audio, n);
    let threshold = 0.1 * percentile(&env_all, 0.95);
    let gt_speed_all = joint_speeds(skeleton, &seq.poses_aa, 0..n, None)?;
    let a0 = (start as u64 * 1600 / 3) as usize;
    let a1 = (n as u64 * 1600 / 3) as usize;
    let audio = &seq.audio[a0.min(seq.audio.len())..a1.min(seq.audio.len())];
    let frames = generate(nets, audio)?;
    let t = frames.len().min(n - start);
    if t < 30 {
        bail!("{}: only {t} held-out frames", seq.id);
    }
    let poses: Vec<f32> = frames[..t]
        .iter()
        .flat_map(|f| f.poses.iter().copied())
        .collect();
    let env = &env_all[start..start + t];
    let speech = sustained_speech(env, threshold);
    let jaw = |p: &[f32]| -> Vec<f64> {
        p.chunks_exact(POSE_AA_DIMS)
            .map(|f| norm3(&f[3 * JAW..3 * JAW + 3]))
            .collect()
    };
    let gt_poses = &seq.poses_aa[start * POSE_AA_DIMS..(start + t) * POSE_AA_DIMS];
    let speed = joint_speeds(skeleton, &poses, 0..t, None)?;
    let upper = joint_speeds(skeleton, &poses, 0..t, Some(&UPPER_JOINTS))?;
    let upper_gt = joint_speeds(skeleton, gt_poses, 0..t, Some(&UPPER_JOINTS))?;
    // Frame speeds of the whole take, held-out span (its first frame's speed looks back
    // into the training span, so it is left out like the generated one's).
    let mean_gt = mean(&gt_speed_all[start + 1..start + t]);
    let (mut run, mut longest) = (0usize, 0usize);
    for i in 1..t {
        if speech[i] && speed[i] < 0.01 * mean_gt {
            run += 1;
            longest = longest.max(run);
        } else if speech[i] {
            run = 0;
        }
    }
    let pick = |v: &[f64], want: bool| -> Vec<f64> {
        (1..t)
            .filter(|&i| speech[i] == want)
            .map(|i| v[i])
            .collect()
    };
    let silence_upper = pick(&upper, false);
    let silence_upper_gt = pick(&upper_gt, false);
    let generation = Generation {
        id: seq.id.clone(),
        frames: t,
        speech_frames: speech.iter().filter(|&&s| s).count(),
        jaw_envelope_r: pearson(&jaw(&poses), env),
        jaw_envelope_r_gt: pearson(&jaw(gt_poses), env),
        mean_speed: mean(&speed[1..]),
        mean_speed_gt: mean_gt,
        speed_ratio: mean(&speed[1..]) / mean_gt.max(1e-9),
        upper_speed_speech: mean(&pick(&upper, true)),
        upper_speed_silence: (silence_upper.len() >= 15).then(|| mean(&silence_upper)),
        upper_speed_speech_gt: mean(&pick(&upper_gt, true)),
        upper_speed_silence_gt: (silence_upper_gt.len() >= 15).then(|| mean(&silence_upper_gt)),
        longest_frozen_speech_s: longest as f64 / 30.0,
    };
    Ok((generation, silent_speeds(&gt_speed_all, &env_all)))
}

/// Per take, the generator on its held-out span; and the ground truth's silent-frame speeds
/// of all takes.
pub(super) fn generation(
    nets: &Nets,
    skeleton: &Skeleton,
    sequences: &[Sequence],
    val_frames: usize,
) -> Result<(Vec<Generation>, Vec<f64>)> {
    let mut generation = Vec::new();
    let mut silent_speeds = Vec::new();
    for seq in sequences {
        let (g, silent) = generation_of(nets, skeleton, seq, val_frames)?;
        generation.push(g);
        silent_speeds.extend(silent);
    }
    Ok((generation, silent_speeds))
}

/// The idle test: `seconds` of digital silence against the ground truth's silent-frame mean
/// speed `gt_silent`.
pub(super) fn silence(
    nets: &Nets,
    skeleton: &Skeleton,
    seconds: f64,
    gt_silent: f64,
) -> Result<Silence> {
    let zeros = vec![0f32; (seconds * 16000.0) as usize];
    let frames = generate(nets, &zeros)?;
    let poses: Vec<f32> = frames
        .iter()
        .flat_map(|f| f.poses.iter().copied())
        .collect();
    let finite = frames.iter().all(|f| {
        f.poses
            .iter()
            .chain(&f.expressions)
            .chain(&f.trans)
            .all(|x| x.is_finite())
    });
    let speed = joint_speeds(skeleton, &poses, 0..frames.len(), None)?;
    let mean_speed = if speed.len() > 1 {
        mean(&speed[1..])
    } else {
        0.0
    };
    let upper = joint_speeds(skeleton, &poses, 0..frames.len(), Some(&UPPER_JOINTS))?;
    let upper_speed = if upper.len() > 1 {
        mean(&upper[1..])
    } else {
        0.0
    };
    Ok(Silence {
        seconds,
        mean_speed,
        upper_speed,
        gt_silent_mean_speed: gt_silent,
        calm: mean_speed < 2.0 * gt_silent,
        finite,
    })
}
