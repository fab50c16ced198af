//! The batched steps of [`StreamSession`]s: [`advance_sessions`] (one frame of every session
//! per network call) and the generator + decoder step behind it and behind
//! [`StreamSession::advance_frames`] (many frames of one session per call).

use super::*;

/// Advances every session as far as its input allows, batching their steps: each round runs
/// one audio-encoder step for every session with pending features, then one generator step
/// for every session with an encoded frame ready. Returns the new frames of each session.
pub fn advance_sessions(
    model: &StreamModel,
    sessions: &mut [&mut StreamSession],
) -> Result<Vec<Vec<Frame>>> {
    if sessions.iter().any(|s| !std::ptr::eq(s.model, model)) {
        return Err(ModelError::Input(
            "all sessions must belong to the model".into(),
        ));
    }
    let mut frames: Vec<Vec<Frame>> = vec![Vec::new(); sessions.len()];
    loop {
        let mut progressed = false;
        // Audio encoders: sessions with features, then sessions flushing the look-ahead.
        for flush in [false, true] {
            let idx: Vec<usize> = (0..sessions.len())
                .filter(|&i| {
                    if flush {
                        sessions[i].features.is_empty() && sessions[i].flush > 0
                    } else {
                        !sessions[i].features.is_empty()
                    }
                })
                .collect();
            if idx.is_empty() {
                continue;
            }
            progressed = true;
            let mut rows = Vec::new();
            if !flush {
                for &i in &idx {
                    if let Some(f) = sessions[i].features.pop_front() {
                        rows.extend(f);
                    }
                }
            } else {
                for &i in &idx {
                    sessions[i].flush -= 1;
                }
            }
            let mut states = select(sessions, &idx, |s| &mut s.generator);
            let (face, body, ready) = model.nets.generator.step_audio(
                if flush { None } else { Some(&rows) },
                1,
                &mut states,
            )?;
            let face = face.to_vec2::<f32>()?;
            let body = body.to_vec2::<f32>()?;
            for (k, &r) in ready.iter().enumerate() {
                sessions[idx[r]]
                    .encoded
                    .push_back((face[k].clone(), body[k].clone()));
            }
        }
        // Generator + decoders for every session with a frame ready.
        let idx: Vec<usize> = (0..sessions.len())
            .filter(|&i| !sessions[i].encoded.is_empty() && sessions[i].words_ready())
            .collect();
        if !idx.is_empty() {
            progressed = true;
            let new = core_step(model, sessions, &idx, 1)?;
            for (k, f) in new.into_iter().enumerate() {
                frames[idx[k]].push(f);
            }
        }
        if !progressed {
            return Ok(frames);
        }
    }
}

/// One generator + decoder step of `frames` frames for each of the sessions `idx` (each holds at
/// least `frames` encoded frames whose words may run): their frames, session by session.
pub(super) fn core_step(
    model: &StreamModel,
    sessions: &mut [&mut StreamSession],
    idx: &[usize],
    t: usize,
) -> Result<Vec<Frame>> {
    let pre = model.nets.cfg.generator.pre_frames as u64;
    // Row `k * t + j` is frame `j` of session `idx[k]`. Copies of what the step reads from
    // the sessions, so that their states can be borrowed.
    let mut encoded: Vec<(Vec<f32>, Vec<f32>)> = Vec::with_capacity(idx.len() * t);
    let mut words: Vec<u32> = Vec::with_capacity(idx.len() * t);
    let mut seeds: Vec<Option<Vec<f32>>> = Vec::with_capacity(idx.len() * t);
    let mut speakers: Vec<u32> = Vec::with_capacity(idx.len() * t);
    for &i in idx {
        let s = &mut *sessions[i];
        for f in s.next_frame..s.next_frame + t as u64 {
            encoded.push(s.encoded.pop_front().unwrap_or_default());
            words.push(s.word_at(f));
            seeds.push((f < pre).then(|| {
                s.seed_rows[f as usize * MOTION_DIMS..(f as usize + 1) * MOTION_DIMS].to_vec()
            }));
            speakers.push(s.cfg.speaker);
        }
    }
    let inputs: Vec<StepInput> = (0..encoded.len())
        .map(|r| StepInput {
            audio_face: &encoded[r].0,
            audio_body: &encoded[r].1,
            word: words[r],
            speaker: speakers[r],
            motion: seeds[r].as_deref(),
        })
        .collect();
    let mut states = select(sessions, idx, |s| &mut s.generator);
    let out = model.nets.generator.step(&inputs, &mut states)?;

    // Codes -> latents (StreamOptions: face and body code choice, the sampler's noise).
    let mut noise: Vec<Vec<f32>> = Vec::with_capacity(inputs.len());
    for &i in idx {
        let s = &mut *sessions[i];
        for f in s.next_frame..s.next_frame + t as u64 {
            noise.push(s.noise.at(model, s.cfg.noise_seed, f));
        }
    }
    let latents = model.part_latents(&out, &noise)?;
    let [mut face, up, hd, lo, g_out] = decode_step(model, sessions, idx, &latents)?;
    model.overwrite_jaw(&out, &mut face)?;

    let mut frames = Vec::with_capacity(inputs.len());
    for (k, &i) in idx.iter().enumerate() {
        let s = &mut *sessions[i];
        for r in k * t..(k + 1) * t {
            let index = s.next_frame;
            s.next_frame += 1;
            let parts = Decoded::row([&face, &up, &hd, &lo, &g_out], r);
            let intensity = s.cfg.intensity;
            frames.push(s.motion.frame(index, &parts, intensity));
        }
    }
    Ok(frames)
}

/// The causal VQ decoders and the global-motion autoencoder of one step for the sessions
/// `idx`, from their part latents (face, upper, hands, lower; `frames` rows per session,
/// session-major): the decoded face, upper, hands and lower vectors and the global-motion
/// output, `[n * frames * width]` each.
fn decode_step(
    model: &StreamModel,
    sessions: &mut [&mut StreamSession],
    idx: &[usize],
    latents: &[Vec<f32>; 4],
) -> Result<[Vec<f32>; 5]> {
    let [face_z, up_z, hd_z, lo_z] = latents;
    let decode = |vq: &VqVae,
                  z: &[f32],
                  part: usize,
                  sessions: &mut [&mut StreamSession]|
     -> Result<Vec<f32>> {
        let mut st = select(sessions, idx, |s| &mut s.decoders[part]);
        Ok(vq.decoder().step_multi(z, &mut st)?)
    };
    let face = decode(&model.nets.face, face_z, 0, sessions)?;
    let up = decode(&model.nets.upper, up_z, 1, sessions)?;
    let hd = decode(&model.nets.hands, hd_z, 2, sessions)?;
    let lo = decode(&model.nets.lower, lo_z, 3, sessions)?;

    // Global motion: re-orthonormalised leg 6D, zero translation, decoded contacts.
    let mut g_in = Vec::with_capacity(lo.len());
    for row in lo.chunks_exact(crate::skeleton::Part::Lower.vq_dims()) {
        global_input_row(row, &mut g_in);
    }
    let mut ge = select(sessions, idx, |s| &mut s.global_encoder);
    let g_lat = model.nets.global.encoder().step_multi(&g_in, &mut ge)?;
    let mut gd = select(sessions, idx, |s| &mut s.global_decoder);
    let g_out = model.nets.global.decoder().step_multi(&g_lat, &mut gd)?;

    Ok([face, up, hd, lo, g_out])
}
