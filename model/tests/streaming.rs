//! The streaming contract: every causal block run chunk by chunk (down to one frame) with
//! carried state equals the same block run on the whole sequence.

use candle_core::{DType, Device, Tensor};
use mambatalk_model::mamba::{MambaModel, MambaScan, MambaState};
use mambatalk_model::transformer::{
    AttentionSpan, KvCache, TransformerDecoderLayer, TransformerEncoderLayer,
};
use mambatalk_model::vq::{VqConfig, VqVae};
use mambatalk_model::weights::seeded_var_builder;

const TOL: f32 = 1e-4;

fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b)
        .expect("sub")
        .abs()
        .expect("abs")
        .flatten_all()
        .expect("flat")
        .max(0)
        .expect("max")
        .to_scalar::<f32>()
        .expect("scalar")
}

fn randn(shape: (usize, usize, usize), seed: u64) -> Tensor {
    // Deterministic pseudo-random input.
    let n = shape.0 * shape.1 * shape.2;
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let data: Vec<f32> = (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect();
    Tensor::from_vec(data, shape, &Device::Cpu).expect("tensor")
}

/// Chunk sizes used everywhere: single frames, primes, and the whole.
fn chunkings(t: usize) -> Vec<Vec<usize>> {
    let mut out = vec![vec![1; t], vec![t]];
    for c in [7usize, 13] {
        let mut v = vec![c; t / c];
        if !t.is_multiple_of(c) {
            v.push(t % c);
        }
        out.push(v);
    }
    // Irregular sizes.
    let mut v = vec![];
    let (mut left, mut k) = (t, 1usize);
    while left > 0 {
        let c = (k * 5 % 11 + 1).min(left);
        v.push(c);
        left -= c;
        k += 1;
    }
    out.push(v);
    out
}

#[test]
fn mamba_scan_chunked_equals_whole() {
    let dev = Device::Cpu;
    let scan =
        MambaScan::new(32, 24, 2, 48, seeded_var_builder(1, DType::F32, &dev)).expect("scan");
    let t = 90;
    let x = randn((2, t, 32), 3);
    let whole = scan.forward(&x).expect("whole");
    for chunks in chunkings(t) {
        // Two independent sequences stepped as a batch of separate states.
        let mut s0 = scan.zero_states(1);
        let mut s1 = scan.zero_states(1);
        let mut outs = vec![];
        let mut at = 0;
        for c in chunks {
            let xc = x.narrow(1, at, c).expect("narrow");
            let mut st: Vec<&mut [MambaState]> = vec![&mut s0, &mut s1];
            outs.push(scan.step_multi(&xc, &mut st).expect("step"));
            at += c;
        }
        let streamed = Tensor::cat(&outs, 1).expect("cat");
        assert!(
            max_diff(&streamed, &whole) < TOL,
            "diff {}",
            max_diff(&streamed, &whole)
        );
    }
}

#[test]
fn causal_encoder_layer_steps_equal_the_masked_sequence() {
    let dev = Device::Cpu;
    let layer = TransformerEncoderLayer::new(32, 4, 32, seeded_var_builder(2, DType::F32, &dev))
        .expect("layer");
    let (t, w) = (70, 16);
    let x = randn((2, t, 32), 5);
    let whole = layer
        .forward_span(&x, AttentionSpan::Causal { window: w })
        .expect("whole");
    let mut caches = [KvCache::new(w, 32), KvCache::new(w, 32)];
    let mut outs = vec![];
    for i in 0..t {
        let xi = x
            .narrow(1, i, 1)
            .expect("narrow")
            .reshape((2, 32))
            .expect("reshape");
        let [c0, c1] = &mut caches;
        outs.push(
            layer
                .step(&xi, &mut [c0, c1])
                .expect("step")
                .unsqueeze(1)
                .expect("unsqueeze"),
        );
    }
    let streamed = Tensor::cat(&outs, 1).expect("cat");
    assert!(
        max_diff(&streamed, &whole) < TOL,
        "diff {}",
        max_diff(&streamed, &whole)
    );
    assert!(caches[0].len() == w);
}

#[test]
fn causal_decoder_layer_steps_equal_the_masked_sequence() {
    let dev = Device::Cpu;
    let layer = TransformerDecoderLayer::new(32, 4, 32, seeded_var_builder(3, DType::F32, &dev))
        .expect("layer");
    let (t, w) = (50, 8);
    let x = randn((1, t, 32), 6);
    let mem = randn((1, t, 32), 7);
    let whole = layer
        .forward_span(&x, &mem, AttentionSpan::Causal { window: w })
        .expect("whole");
    let (mut sc, mut cc) = (KvCache::new(w, 32), KvCache::new(w, 32));
    let mut outs = vec![];
    for i in 0..t {
        let xi = x.narrow(1, i, 1).expect("x").reshape((1, 32)).expect("r");
        let mi = mem.narrow(1, i, 1).expect("m").reshape((1, 32)).expect("r");
        outs.push(
            layer
                .step(&xi, &mi, &mut [&mut sc], &mut [&mut cc])
                .expect("step")
                .unsqueeze(1)
                .expect("u"),
        );
    }
    let streamed = Tensor::cat(&outs, 1).expect("cat");
    assert!(
        max_diff(&streamed, &whole) < TOL,
        "diff {}",
        max_diff(&streamed, &whole)
    );
}

#[test]
fn causal_mamba_model_steps_equal_the_sequence() {
    let dev = Device::Cpu;
    let model = MambaModel::new(32, 1, 32, seeded_var_builder(4, DType::F32, &dev)).expect("model");
    let (t, w) = (40, 12);
    let x = randn((1, t, 32), 8);
    let whole = model
        .forward_span(&x, AttentionSpan::Causal { window: w })
        .expect("whole");
    let mut cache = KvCache::new(w, 32);
    let mut states = model.zero_states();
    let mut outs = vec![];
    for i in 0..t {
        let xi = x.narrow(1, i, 1).expect("x");
        let mut st: Vec<&mut [MambaState]> = vec![&mut states];
        outs.push(
            model
                .step_multi(&xi, &mut [&mut cache], &mut st)
                .expect("step"),
        );
    }
    let streamed = Tensor::cat(&outs, 1).expect("cat");
    assert!(
        max_diff(&streamed, &whole) < TOL,
        "diff {}",
        max_diff(&streamed, &whole)
    );
}

#[test]
fn causal_vq_decoder_streams_frame_by_frame() {
    let dev = Device::Cpu;
    let cfg = VqConfig {
        layers: 2,
        width: 32,
        dims: 78,
        codebook: 16,
        beta: 1.0,
        causal: true,
    };
    let vq = VqVae::new(cfg, seeded_var_builder(5, DType::F32, &dev)).expect("vq");
    let t = 45;
    let z = randn((1, t, 32), 9);
    let whole = vq.decode_latent(&z).expect("whole");
    let mut st = vq.decoder().stream_state().expect("state");
    let zs = z.flatten_all().expect("f").to_vec1::<f32>().expect("v");
    let mut out = vec![];
    for i in 0..t {
        out.extend(
            vq.decoder()
                .step_multi(&zs[i * 32..(i + 1) * 32], &mut [&mut st])
                .expect("step"),
        );
    }
    let streamed = Tensor::from_vec(out, (1, t, 78), &dev).expect("t");
    assert!(
        max_diff(&streamed, &whole) < TOL,
        "diff {}",
        max_diff(&streamed, &whole)
    );
}

mod generator {
    use super::*;
    use mambatalk_model::generator::{
        Generator, GeneratorConfig, GeneratorInput, StepInput, StreamOptions,
    };
    use mambatalk_model::stream::frontend::FrontEndConfig;

    pub(crate) fn small_stream_config() -> GeneratorConfig {
        GeneratorConfig {
            hidden_size: 32,
            audio_f: 32,
            motion_f: 16,
            vae_codebook_size: 16,
            word_index_num: 12,
            word_dims: 8,
            stream: Some(StreamOptions {
                front_end: FrontEndConfig {
                    n_fft: 256,
                    n_mels: 10,
                    ..FrontEndConfig::default()
                },
                window: 8,
                audio_layers: 2,
                audio_lookahead: 2,
                ..GeneratorConfig::stream_default()
                    .stream
                    .expect("stream options")
            }),
            ..GeneratorConfig::stream_default()
        }
    }

    /// The whole `stream` generator stepped frame by frame (audio encoders with their
    /// look-ahead, then the core) equals its causal whole-sequence forward.
    #[test]
    fn stream_generator_steps_equal_the_whole_sequence() {
        let dev = Device::Cpu;
        let cfg = small_stream_config();
        let g = Generator::new(cfg.clone(), seeded_var_builder(11, DType::F32, &dev))
            .expect("generator");
        let t = 40;
        let f = 12;
        let feats = randn((1, t, f), 21);
        let words: Vec<u32> = (0..t as u32).map(|i| i % 12).collect();
        let words_t = Tensor::from_vec(words.clone(), (1, t), &dev).expect("w");
        let speakers = Tensor::full(3u32, (1, t), &dev).expect("s");
        let motion = randn((1, t, 337), 22);
        let mut mask = vec![1f32; t * 337];
        mask[..4 * 337].fill(0.0);
        let mask = Tensor::from_vec(mask, (1, t, 337), &dev).expect("m");
        let whole = g
            .forward(&GeneratorInput {
                audio: &feats,
                words: &words_t,
                speakers: &speakers,
                motion: &motion,
                mask: &mask,
            })
            .expect("whole");

        let mut st = g.stream_state().expect("state");
        let fv = feats.flatten_all().expect("f").to_vec1::<f32>().expect("v");
        let mv = motion
            .flatten_all()
            .expect("f")
            .to_vec1::<f32>()
            .expect("v");
        let mut outs = vec![];
        let core = |face: &Tensor,
                    body: &Tensor,
                    st: &mut mambatalk_model::generator::GeneratorState,
                    outs: &mut Vec<Tensor>| {
            let i = st.frame();
            let fr = face.flatten_all().expect("f").to_vec1::<f32>().expect("v");
            let br = body.flatten_all().expect("f").to_vec1::<f32>().expect("v");
            let m = (i < 4).then(|| &mv[i * 337..(i + 1) * 337]);
            let input = StepInput {
                audio_face: &fr,
                audio_body: &br,
                word: words[i],
                speaker: 3,
                motion: m,
            };
            let o = g.step(&[input], &mut [st]).expect("step");
            outs.push(
                Tensor::cat(&[o.rec_face, o.cls_upper, o.rec_lower, o.cls_hands], 2).expect("cat"),
            );
        };
        for i in 0..t {
            let (face, body, idx) = g
                .step_audio(Some(&fv[i * f..(i + 1) * f]), 1, &mut [&mut st])
                .expect("audio");
            if !idx.is_empty() {
                core(&face, &body, &mut st, &mut outs);
            }
        }
        for _ in 0..g.audio_lookahead() {
            let (face, body, idx) = g.step_audio(None, 1, &mut [&mut st]).expect("flush");
            assert_eq!(idx, vec![0]);
            core(&face, &body, &mut st, &mut outs);
        }
        let streamed = Tensor::cat(&outs, 1).expect("cat");
        let expected = Tensor::cat(
            &[
                whole.rec_face,
                whole.cls_upper,
                whole.rec_lower,
                whole.cls_hands,
            ],
            2,
        )
        .expect("cat");
        assert_eq!(streamed.dims(), expected.dims());
        let d = max_diff(&streamed, &expected);
        assert!(d < TOL, "diff {d}");
    }
}

mod session {
    use super::*;
    use mambatalk_model::config::ModelConfig;
    use mambatalk_model::stream::frontend::frame_centre;
    use mambatalk_model::stream::session::{
        Frame, INTERRUPT_FRAMES, SessionConfig, StreamModel, StreamSession, advance_sessions,
    };

    fn model() -> StreamModel {
        StreamModel::from_var_builder(
            ModelConfig::default_stream(),
            seeded_var_builder(31, DType::F32, &Device::Cpu),
        )
        .expect("stream model")
    }

    /// The BEAT2 sample (64 s of real speech, 16 kHz).
    fn speech() -> Vec<f32> {
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../tests/data/beat2/2_scott_0_1_1.wav"
        );
        mambatalk_model::data::wav::read_wav_16k_mono(std::path::Path::new(path))
            .expect("sample wav")
    }

    fn run(
        model: &StreamModel,
        pcm: &[f32],
        chunks: &mut dyn Iterator<Item = usize>,
    ) -> Vec<Frame> {
        let mut s = StreamSession::new(
            model,
            SessionConfig {
                speaker: 1,
                ..Default::default()
            },
        )
        .expect("session");
        let mut frames = vec![];
        let mut at = 0;
        while at < pcm.len() {
            let c = chunks.next().unwrap_or(pcm.len()).clamp(1, pcm.len() - at);
            frames.extend(s.push_pcm(&pcm[at..at + c]).expect("push"));
            at += c;
        }
        frames.extend(s.finish().expect("finish"));
        assert!(s.is_done());
        frames
    }

    /// Rotation matrices of a frame's joints: axis-angle near pi is ill-conditioned (a 1e-7
    /// change of the decoded 6D can move it by 1e-3), so poses are compared as rotations.
    use mambatalk_model::rotation::axis_angles_to_matrices as matrices;

    /// Max difference of two frame sequences (same indices and time codes required).
    fn frame_diff(a: &[Frame], b: &[Frame]) -> f32 {
        assert_eq!(a.len(), b.len());
        let mut d = 0f32;
        for (x, y) in a.iter().zip(b) {
            assert_eq!((x.index, x.time_code), (y.index, y.time_code));
            let (mx, my) = (matrices(&x.poses), matrices(&y.poses));
            for (p, q) in mx
                .iter()
                .chain(&x.expressions)
                .chain(&x.trans)
                .chain(&x.contacts)
                .zip(
                    my.iter()
                        .chain(&y.expressions)
                        .chain(&y.trans)
                        .chain(&y.contacts),
                )
            {
                d = d.max((p - q).abs());
            }
        }
        d
    }

    #[test]
    fn session_equals_the_whole_sequence_model_for_any_chunking() {
        let model = model();
        let pcm = speech();
        assert!(pcm.len() >= 60 * 16000);
        let whole = model
            .offline(
                &pcm,
                &SessionConfig {
                    speaker: 1,
                    ..Default::default()
                },
            )
            .expect("offline");
        assert_eq!(
            whole.len() as u64,
            mambatalk_model::stream::frontend::frames_for_samples(pcm.len() as u64)
        );
        let mut rng = 12345u64;
        let mut random = std::iter::from_fn(move || {
            rng ^= rng << 13;
            rng ^= rng >> 7;
            rng ^= rng << 17;
            Some((rng % 4000) as usize + 1)
        });
        let chunkings: Vec<(&str, Box<dyn Iterator<Item = usize>>)> = vec![
            ("whole", Box::new(std::iter::once(pcm.len()))),
            ("1 sample", Box::new(std::iter::repeat(1))),
            ("7", Box::new(std::iter::repeat(7))),
            ("333", Box::new(std::iter::repeat(333))),
            ("1601", Box::new(std::iter::repeat(1601))),
            ("20 ms", Box::new(std::iter::repeat(320))),
            ("100 ms", Box::new(std::iter::repeat(1600))),
            (
                "random",
                Box::new(std::iter::from_fn(move || random.next())),
            ),
        ];
        let mut first: Option<Vec<Frame>> = None;
        for (name, mut chunks) in chunkings {
            let frames = run(&model, &pcm, &mut *chunks);
            // Every chunking gives the same frames, bit for bit.
            match &first {
                None => first = Some(frames.clone()),
                Some(f) => assert!(
                    f == &frames,
                    "{name}: frames differ from the first chunking's"
                ),
            }
            // Against the whole-sequence run: the streaming attention holds keys and values in
            // f16 and the offline run rounds its own the same way, but the two compute them
            // with different kernels (f32 differences near 1e-7), and a value that close to a
            // rounding boundary of f16 rounds the other way, an f16 step (2^-11 relative).
            // With these random weights that moves the output by up to 1.2e-3 (f32 caches:
            // 1e-4, the previous bound; f16 against f32 caches here: 4.5e-3). The shipped
            // model keeps 1e-4 (the_shipped_f16_model_keeps_both_equalities).
            let d = frame_diff(&frames, &whole);
            assert!(d < 3e-3, "{name}: max diff {d}");
            assert!(
                frames.iter().all(|f| f
                    .poses
                    .iter()
                    .chain(&f.expressions)
                    .chain(&f.trans)
                    .all(|v| v.is_finite())),
                "{name}: non-finite output"
            );
        }
    }

    /// Output smoothing and latent code choice are carried state like the rest: chunked
    /// sessions still equal the offline run, and smoothing lowers frame-to-frame motion.
    #[test]
    fn smoothing_and_latent_codes_keep_chunking_invariance() {
        use mambatalk_model::generator::CodeChoice;
        let pcm = speech();
        let pcm = &pcm[..16000 * 8];
        let mut cfg = ModelConfig::default_stream();
        let opts = cfg.generator.stream.as_mut().expect("stream options");
        opts.smoothing = 0.5;
        opts.body_codes = CodeChoice::Latent;
        let smooth =
            StreamModel::from_var_builder(cfg, seeded_var_builder(31, DType::F32, &Device::Cpu))
                .expect("model");
        let whole = smooth
            .offline(
                pcm,
                &SessionConfig {
                    speaker: 1,
                    ..Default::default()
                },
            )
            .expect("offline");
        for chunk in [1usize, 333, 1600] {
            let frames = run(&smooth, pcm, &mut std::iter::repeat(chunk));
            let d = frame_diff(&frames, &whole);
            assert!(d < 1e-4, "chunks of {chunk}: max diff {d}");
        }
        // The same weights unsmoothed (latent codes) move more from frame to frame.
        let mut cfg = ModelConfig::default_stream();
        cfg.generator
            .stream
            .as_mut()
            .expect("stream options")
            .body_codes = CodeChoice::Latent;
        let raw =
            StreamModel::from_var_builder(cfg, seeded_var_builder(31, DType::F32, &Device::Cpu))
                .expect("model");
        let rough = raw
            .offline(
                pcm,
                &SessionConfig {
                    speaker: 1,
                    ..Default::default()
                },
            )
            .expect("offline");
        let jitter = |f: &[Frame]| -> f32 {
            f.windows(2)
                .map(|w| {
                    w[0].expressions
                        .iter()
                        .zip(&w[1].expressions)
                        .map(|(a, b)| (a - b).abs())
                        .sum::<f32>()
                })
                .sum()
        };
        assert!(
            jitter(&whole) < 0.8 * jitter(&rough),
            "smoothed {} vs raw {}",
            jitter(&whole),
            jitter(&rough)
        );
    }

    /// A model with sampled body codes (and, with `face`, sampled face codes too; without,
    /// the nearest code of the widened face latent).
    fn sampling_model(face: bool) -> StreamModel {
        use mambatalk_model::generator::{CodeChoice, FaceChoice};
        let mut cfg = ModelConfig::default_stream();
        let opts = cfg.generator.stream.as_mut().expect("stream options");
        opts.body_codes = CodeChoice::Soft;
        opts.face_codes = if face {
            FaceChoice::Soft
        } else {
            FaceChoice::Nearest
        };
        opts.noise = 1.5;
        opts.temperature = 0.5;
        opts.noise_frames = 12;
        // Spread only applies to a regressed face latent (the body-only model here).
        opts.face_spread = 1.3;
        StreamModel::from_var_builder(cfg, seeded_var_builder(31, DType::F32, &Device::Cpu))
            .expect("model")
    }

    fn seeded(seed: u64) -> SessionConfig {
        SessionConfig {
            speaker: 1,
            noise_seed: seed,
            ..Default::default()
        }
    }

    /// The code sampler (soft codes with seeded noise) depends on nothing but the input, the
    /// noise seed and the frame index: chunked equals offline, a session batched with another
    /// equals its solo run, the same seed repeats, and another seed gives other motion; with
    /// the face sampled too, and with the body alone.
    #[test]
    fn sampled_codes_keep_chunking_and_batching_invariance() {
        use mambatalk_model::stream::session::advance_sessions;
        let pcm = speech();
        let pcm = &pcm[..16000 * 6];
        for face in [false, true] {
            let model = sampling_model(face);
            let whole = model.offline(pcm, &seeded(5)).expect("offline");
            for chunk in [1usize, 333, 1600] {
                let mut s = StreamSession::new(&model, seeded(5)).expect("session");
                let mut frames = vec![];
                for c in pcm.chunks(chunk) {
                    frames.extend(s.push_pcm(c).expect("push"));
                }
                frames.extend(s.finish().expect("finish"));
                let d = frame_diff(&frames, &whole);
                assert!(d < 1e-4, "face {face}, chunks of {chunk}: max diff {d}");
            }
            let other = model.offline(pcm, &seeded(6)).expect("offline");
            assert!(
                frame_diff(&other, &whole) > 1e-2,
                "another noise seed gives other motion"
            );
            // Two sessions (seeds 5 and 6) advanced together equal their solo runs.
            let mut a = StreamSession::new(&model, seeded(5)).expect("session");
            let mut b = StreamSession::new(&model, seeded(6)).expect("session");
            let (mut fa, mut fb) = (vec![], vec![]);
            for c in pcm.chunks(1600) {
                a.feed_pcm(c).expect("feed");
                b.feed_pcm(c).expect("feed");
                let mut out = advance_sessions(&model, &mut [&mut a, &mut b]).expect("advance");
                fb.extend(out.pop().unwrap_or_default());
                fa.extend(out.pop().unwrap_or_default());
            }
            fa.extend(a.finish().expect("finish"));
            fb.extend(b.finish().expect("finish"));
            assert!(frame_diff(&fa, &whole) < 1e-4);
            assert!(frame_diff(&fb, &other) < 1e-4);
        }
    }

    /// A model with a jaw head ([`StreamOptions::jaw_head`]) at jaw gain `gain`, on the
    /// seeded weights of [`model`] (the head's weights are new names, so every other weight is
    /// the same).
    fn jaw_model(gain: f32) -> StreamModel {
        let mut cfg = ModelConfig::default_stream();
        let opts = cfg.generator.stream.as_mut().expect("stream options");
        opts.jaw_head = true;
        opts.jaw_gain = gain;
        StreamModel::from_var_builder(cfg, seeded_var_builder(31, DType::F32, &Device::Cpu))
            .expect("model")
    }

    /// The jaw head replaces the jaw alone: the expressions and the body are those of the
    /// same weights without the head, the jaw differs, the gain moves it, and chunked and
    /// batched sessions equal the offline run.
    #[test]
    fn a_jaw_head_replaces_the_jaw_alone_and_keeps_the_equalities() {
        let pcm = speech();
        let pcm = &pcm[..16000 * 5];
        let cfg = SessionConfig {
            speaker: 1,
            ..Default::default()
        };
        let plain = model().offline(pcm, &cfg).expect("offline");
        let jaw = jaw_model(1.0);
        let whole = jaw.offline(pcm, &cfg).expect("offline");
        let wider = jaw_model(2.0).offline(pcm, &cfg).expect("offline");
        assert_eq!(plain.len(), whole.len());
        let jaw_of = |f: &Frame| f.poses[66..69].to_vec();
        let (mut jaw_moved, mut gain_moved) = (0f32, 0f32);
        for ((p, j), w) in plain.iter().zip(&whole).zip(&wider) {
            assert_eq!(p.expressions, j.expressions);
            assert_eq!(p.poses[..66], j.poses[..66]);
            assert_eq!(p.poses[69..], j.poses[69..]);
            for ((a, b), c) in jaw_of(p).iter().zip(jaw_of(j)).zip(jaw_of(w)) {
                jaw_moved = jaw_moved.max((a - b).abs());
                gain_moved = gain_moved.max((b - c).abs());
            }
        }
        assert!(jaw_moved > 1e-3, "the head did not change the jaw");
        assert!(gain_moved > 1e-3, "the gain did not move the jaw");
        for chunk in [1usize, 333, 1600] {
            let frames = run(&jaw, pcm, &mut std::iter::repeat(chunk));
            let d = frame_diff(&frames, &whole);
            assert!(d < 1e-4, "chunks of {chunk}: max diff {d}");
        }
        let mut a = StreamSession::new(&jaw, cfg.clone()).expect("session");
        let mut b = StreamSession::new(&jaw, cfg.clone()).expect("session");
        let (mut fa, mut fb) = (vec![], vec![]);
        for (i, c) in pcm.chunks(1600).enumerate() {
            a.feed_pcm(c).expect("feed");
            // The second session runs 100 ms behind, so batches mix frame indices.
            if i > 0 {
                b.feed_pcm(&pcm[(i - 1) * 1600..i * 1600]).expect("feed");
            }
            let mut out = advance_sessions(&jaw, &mut [&mut a, &mut b]).expect("advance");
            fb.extend(out.pop().unwrap_or_default());
            fa.extend(out.pop().unwrap_or_default());
        }
        let done = pcm.len().div_ceil(1600) - 1;
        b.feed_pcm(&pcm[done * 1600..]).expect("feed");
        fa.extend(a.finish().expect("finish"));
        fb.extend(b.finish().expect("finish"));
        assert!(frame_diff(&fa, &whole) < 1e-4);
        assert!(frame_diff(&fb, &whole) < 1e-4);
    }

    /// Sampling the face draws its own noise: the expressions change with the seed, and the
    /// body's sample (the upper-body joints) is the one the body-only sampler gives.
    #[test]
    fn sampled_face_has_its_own_noise_and_leaves_the_body_unchanged() {
        let pcm = speech();
        let pcm = &pcm[..16000 * 4];
        let body_only = sampling_model(false)
            .offline(pcm, &seeded(5))
            .expect("offline");
        let sampled = sampling_model(true);
        let with_face = sampled.offline(pcm, &seeded(5)).expect("offline");
        let other = sampled.offline(pcm, &seeded(6)).expect("offline");
        assert_eq!(body_only.len(), with_face.len());
        let upper = |f: &Frame| -> Vec<f32> {
            [3usize, 6, 9, 13, 14, 16, 17, 18, 19]
                .iter()
                .flat_map(|&j| f.poses[3 * j..3 * j + 3].to_vec())
                .collect()
        };
        for (a, b) in body_only.iter().zip(&with_face) {
            for (x, y) in upper(a).iter().zip(upper(b)) {
                assert!((x - y).abs() < 1e-5, "body changed: {x} vs {y}");
            }
        }
        let expr_diff = with_face
            .iter()
            .zip(&other)
            .flat_map(|(a, b)| a.expressions.iter().zip(&b.expressions))
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        let spread = |frames: &[Frame]| -> f32 {
            let n = frames.len() as f32;
            let (mut d, w) = (0f32, frames[0].expressions.len());
            for c in 0..w {
                let mean = frames.iter().map(|f| f.expressions[c]).sum::<f32>() / n;
                d += frames
                    .iter()
                    .map(|f| (f.expressions[c] - mean).powi(2))
                    .sum::<f32>()
                    / n;
            }
            (d / w as f32).sqrt()
        };
        // With the face taken from the regressed latent the seed changes nothing; sampled,
        // the two seeds differ by a sizeable part of the expressions' own spread.
        let scale = spread(&with_face);
        assert!(
            expr_diff > 0.1 * scale,
            "the face sample follows the seed ({expr_diff} against a spread of {scale})"
        );
    }

    #[test]
    fn frames_are_emitted_exactly_when_their_lookahead_has_arrived() {
        let model = model();
        let (la, extra) = model.latency();
        let pcm = speech();
        let mut s = StreamSession::new(&model, SessionConfig::default()).expect("session");
        let mut emitted = 0u64;
        let mut received = 0u64;
        let mut k = 1usize;
        for chunk in pcm[..16000 * 3].chunks(97) {
            emitted += s.push_pcm(chunk).expect("push").len() as u64;
            received += chunk.len() as u64;
            k += 1;
            // Frame i is ready iff samples up to centre(i + la) + extra arrived.
            let ready = (0..)
                .take_while(|&i| frame_centre(i + la as u64) + extra as u64 <= received)
                .count() as u64;
            assert_eq!(emitted, ready, "after {received} samples");
            // The same rule in the one number the server declares.
            let declared = (0..)
                .take_while(|&i| frame_centre(i) + model.latency_samples() <= received)
                .count() as u64;
            assert_eq!(emitted, declared, "after {received} samples");
        }
        assert!(k > 10 && emitted > 80);
        assert_eq!(model.latency_samples(), 1856);
        assert!(
            model.latency_ms() <= 150.0,
            "declared latency {} ms",
            model.latency_ms()
        );
    }

    /// Sessions stepped together (different audio, chunkings, start and end times) give the
    /// frames each gives alone.
    #[test]
    fn batched_sessions_equal_solo_sessions() {
        let model = model();
        let pcm = speech();
        // (audio offset, length, chunk size, joins at round, speaker)
        let plans = [
            (0usize, 16000 * 6, 320usize, 0usize, 1u32),
            (16000 * 10, 16000 * 4, 1601, 3, 2),
            (16000 * 20, 16000 * 8, 777, 0, 5),
            (16000 * 30, 16000 * 3, 4000, 40, 1),
        ];
        let cfg = |sp: u32| SessionConfig {
            speaker: sp,
            ..Default::default()
        };
        let solo: Vec<Vec<Frame>> = plans
            .iter()
            .map(|&(off, len, chunk, _, sp)| {
                let mut s = StreamSession::new(&model, cfg(sp)).expect("session");
                let mut f = vec![];
                for c in pcm[off..off + len].chunks(chunk) {
                    f.extend(s.push_pcm(c).expect("push"));
                }
                f.extend(s.finish().expect("finish"));
                f
            })
            .collect();
        let mut sessions: Vec<StreamSession> = plans
            .iter()
            .map(|p| StreamSession::new(&model, cfg(p.4)).expect("session"))
            .collect();
        let mut cursor = vec![0usize; plans.len()];
        let mut out: Vec<Vec<Frame>> = vec![vec![]; plans.len()];
        let mut round = 0;
        loop {
            let mut active = vec![];
            for (i, &(off, len, chunk, join, _)) in plans.iter().enumerate() {
                if round < join || sessions[i].is_done() {
                    continue;
                }
                if cursor[i] < len {
                    let end = (cursor[i] + chunk).min(len);
                    sessions[i]
                        .feed_pcm(&pcm[off + cursor[i]..off + end])
                        .expect("feed");
                    cursor[i] = end;
                } else {
                    // Leaves: the remaining frames come out of finish.
                    out[i].extend(sessions[i].finish().expect("finish"));
                    continue;
                }
                active.push(i);
            }
            if active.is_empty() && sessions.iter().all(|s| s.is_done()) {
                break;
            }
            let mut refs: Vec<&mut StreamSession> = sessions
                .iter_mut()
                .enumerate()
                .filter(|(i, _)| active.contains(i))
                .map(|(_, s)| s)
                .collect();
            let new = advance_sessions(&model, &mut refs).expect("advance");
            for (k, f) in new.into_iter().enumerate() {
                out[active[k]].extend(f);
            }
            round += 1;
        }
        for i in 0..plans.len() {
            let d = frame_diff(&out[i], &solo[i]);
            assert!(d < 1e-5, "session {i}: max diff {d}");
        }
    }

    /// The shipped default model is stored in f16, so its few-row products run on f16
    /// copies of the weights: chunked sessions still equal the offline run, and batched
    /// sessions their solo runs.
    #[test]
    fn the_shipped_f16_model_keeps_both_equalities() {
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../server/weights/default.safetensors"
        );
        let model = StreamModel::from_checkpoint(path.as_ref(), &Device::Cpu).expect("model");
        let pcm = speech()[16000 * 5..16000 * 17].to_vec();
        let whole = model
            .offline(
                &pcm,
                &SessionConfig {
                    speaker: 1,
                    ..Default::default()
                },
            )
            .expect("offline");
        for chunk in [320usize, 1601] {
            let frames = run(&model, &pcm, &mut std::iter::repeat(chunk));
            let d = frame_diff(&frames, &whole);
            assert!(d < 1e-4, "chunks of {chunk}: max diff {d}");
        }
        let solo = run(&model, &pcm, &mut std::iter::repeat(533));
        let mut sessions: Vec<StreamSession> = (0..5)
            .map(|i| {
                StreamSession::new(
                    &model,
                    SessionConfig {
                        speaker: 1 + u32::from(i > 0),
                        ..Default::default()
                    },
                )
                .expect("session")
            })
            .collect();
        let mut first = vec![];
        for c in pcm.chunks(533) {
            for (i, s) in sessions.iter_mut().enumerate() {
                let off = (i * 16000) % (pcm.len() - 533);
                s.feed_pcm(if i == 0 { c } else { &pcm[off..off + c.len()] })
                    .expect("feed");
            }
            let mut refs: Vec<&mut StreamSession> = sessions.iter_mut().collect();
            first.extend(
                advance_sessions(&model, &mut refs)
                    .expect("advance")
                    .swap_remove(0),
            );
        }
        first.extend(sessions[0].finish().expect("finish"));
        let d = frame_diff(&first, &solo);
        if mambatalk_model::nn::few_row_kernel_rows() >= sessions.len() {
            assert_eq!(
                d, 0.0,
                "a session batched with others differs from its solo run"
            );
        } else {
            assert!(
                d < 1e-5,
                "a session batched with others differs from its solo run by {d}"
            );
        }
    }

    /// A session advanced many frames per network call ([`StreamSession::advance_frames`],
    /// the HTTP path) gives the frames of one advanced frame by frame, whatever the bound
    /// and however the audio came: with the sampler's noise, with words, and with the shipped
    /// f16 model (whose weights the few-row kernel and the GEMM read alike).
    #[test]
    fn frames_in_bulk_equal_frames_one_at_a_time() {
        use mambatalk_model::stream::session::Word;
        let pcm = speech()[16000 * 3..16000 * 11].to_vec();
        let shipped = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../server/weights/default.safetensors"
        );
        let shipped = StreamModel::from_checkpoint(shipped.as_ref(), &Device::Cpu).expect("model");
        let words = [
            Word {
                word: "the".into(),
                start: 0.2,
                end: 0.5,
            },
            Word {
                word: "so".into(),
                start: 1.0,
                end: 1.6,
            },
        ];
        let cases: [(&StreamModel, SessionConfig); 2] = [
            (&sampling_model(false), seeded(9)),
            (
                &shipped,
                SessionConfig {
                    speaker: 1,
                    noise_seed: 4,
                    vocab: shipped.config().vocab_map(),
                    ..Default::default()
                },
            ),
        ];
        for (model, cfg) in cases {
            let mut one = StreamSession::new(model, cfg.clone()).expect("session");
            let mut reference = one.push_words(&words).expect("words");
            for c in pcm.chunks(533) {
                reference.extend(one.push_pcm(c).expect("push"));
            }
            reference.extend(one.finish().expect("finish"));
            let rows = mambatalk_model::nn::few_row_kernel_rows();
            for (bound, piece) in [
                (1usize, 16000usize),
                (7, 5000),
                (rows.clamp(1, 32), 48000),
                (64, 48000),
                (4096, pcm.len()),
            ] {
                let mut s = StreamSession::new(model, cfg.clone()).expect("session");
                let mut frames = s.push_words(&words).expect("words");
                let mut largest = 0;
                for c in pcm.chunks(piece) {
                    s.feed_pcm(c).expect("feed");
                    while s.pending_frames() > 0 {
                        let got = s.advance_frames(bound).expect("bulk");
                        assert!(
                            got.len() <= bound,
                            "{} frames for a bound of {bound}",
                            got.len()
                        );
                        largest = largest.max(got.len());
                        frames.extend(got);
                    }
                }
                frames.extend(s.finish().expect("finish"));
                assert!(s.is_done());
                // Every frame but the look-ahead's last 3 can come in one call.
                assert!(
                    largest >= bound.min(piece * 30 / 16000 - 3),
                    "{largest} frames per call"
                );
                let d = frame_diff(&frames, &reference);
                if bound <= rows {
                    // Every row through the same few-row kernel as a frame of its own.
                    assert_eq!(d, 0.0, "bound {bound}, pieces of {piece}");
                } else {
                    assert!(d < 1e-4, "bound {bound}, pieces of {piece}: max diff {d}");
                }
            }
        }
    }

    #[test]
    fn state_size_does_not_grow_and_outputs_stay_finite() {
        let cfg = ModelConfig {
            generator: mambatalk_model::generator::GeneratorConfig {
                hidden_size: 32,
                audio_f: 32,
                motion_f: 16,
                vae_codebook_size: 16,
                ..mambatalk_model::generator::GeneratorConfig::stream_default()
            },
            ..ModelConfig::default_stream()
        };
        let k = 16;
        let cfg = ModelConfig {
            face: mambatalk_model::vq::VqConfig {
                width: k,
                codebook: k,
                ..cfg.face
            },
            upper: mambatalk_model::vq::VqConfig {
                width: k,
                codebook: k,
                ..cfg.upper
            },
            hands: mambatalk_model::vq::VqConfig {
                width: k,
                codebook: k,
                ..cfg.hands
            },
            lower: mambatalk_model::vq::VqConfig {
                width: k,
                codebook: k,
                ..cfg.lower
            },
            global: mambatalk_model::vq::VqConfig {
                width: k,
                ..cfg.global
            },
            ..cfg
        };
        let model =
            StreamModel::from_var_builder(cfg, seeded_var_builder(41, DType::F32, &Device::Cpu))
                .expect("model");
        let pcm = speech();
        let mut s = StreamSession::new(&model, SessionConfig::default()).expect("session");
        s.push_pcm(&pcm[..16000]).expect("1 s");
        let after_1s = s.state_bytes();
        let mut last = vec![];
        // 30 minutes: the sample over and over.
        let mut fed = 16000usize;
        while fed < 30 * 60 * 16000 {
            let start = fed % pcm.len();
            let end = (start + 16000).min(pcm.len());
            last = s.push_pcm(&pcm[start..end]).expect("push");
            fed += end - start;
            assert!(
                last.iter().all(|f| f
                    .poses
                    .iter()
                    .chain(&f.expressions)
                    .chain(&f.trans)
                    .all(|v| v.is_finite())),
                "non-finite output at {fed}"
            );
        }
        assert!(!last.is_empty());
        assert_eq!(
            s.state_bytes(),
            after_1s,
            "state grew from {after_1s} bytes"
        );
    }

    #[test]
    fn interrupt_returns_smoothly_to_rest_and_the_session_continues() {
        let model = model();
        let pcm = speech();
        let cfg = SessionConfig {
            speaker: 1,
            ..Default::default()
        };
        // A twin session without the interrupt gives the live motion to compare with.
        let mut live = StreamSession::new(&model, cfg.clone()).expect("session");
        let mut s = StreamSession::new(&model, cfg).expect("session");
        let (a, c) = (16000 * 3, 16000 * 6);
        let before = s.push_pcm(&pcm[..a]).expect("3 s");
        let live_before = live.push_pcm(&pcm[..a]).expect("3 s");
        assert_eq!(before, live_before);
        assert!(
            s.interrupt().expect("interrupt").is_empty(),
            "interrupt itself emits nothing new"
        );
        let mut frames = s.push_pcm(&pcm[a..c]).expect("3 s more");
        frames.extend(s.finish().expect("finish"));
        let mut twin = live.push_pcm(&pcm[a..c]).expect("3 s more");
        twin.extend(live.finish().expect("finish"));
        assert_eq!(frames.len(), twin.len());
        assert!(s.is_done());
        // Per frame, the interrupted pose is the live one scaled towards rest (axis-angle of every
        // joint but the pelvis, and the expressions) by a factor that moves by at most 1/K per
        // frame: 1 -> 0 over K frames, 0 while older audio plays out, 0 -> 1 over K frames.
        let scale = |f: &Frame, l: &Frame| -> f32 {
            let (num, den) = f.poses[3..]
                .iter()
                .zip(&l.poses[3..])
                .fold((0f32, 0f32), |(n, d), (x, y)| (n + x * y, d + y * y));
            if den > 0.0 { num / den } else { 1.0 }
        };
        let resume = mambatalk_model::stream::frontend::frames_for_samples(a as u64);
        let mut prev = 1f32;
        let mut reached_rest = None;
        let k = INTERRUPT_FRAMES as f32;
        for (f, l) in frames.iter().zip(&twin) {
            assert_eq!(
                f.poses[..3],
                l.poses[..3],
                "the pelvis keeps its orientation"
            );
            let w = scale(f, l);
            for (x, y) in f.poses[3..].iter().zip(&l.poses[3..]) {
                assert!(
                    (x - w * y).abs() <= 1e-5 * (1.0 + y.abs()),
                    "frame {}: not a scaled pose",
                    f.index
                );
            }
            assert!(
                (w - prev).abs() <= 1.0 / k + 1e-5,
                "frame {}: blend jumped from {prev} to {w}",
                f.index
            );
            if w == 0.0 && reached_rest.is_none() {
                reached_rest = Some(f.index);
                assert!(f.expressions.iter().all(|&v| v == 0.0));
            }
            if f.index < resume {
                assert!(w <= prev + 1e-6, "no return before the newer audio");
            }
            prev = w;
        }
        let first = frames[0].index;
        assert_eq!(
            reached_rest,
            Some(first + INTERRUPT_FRAMES as u64 - 1),
            "rest is reached after {INTERRUPT_FRAMES} frames"
        );
        assert!((prev - 1.0).abs() < 1e-6, "live motion came back");
        let idx: Vec<u64> = before.iter().chain(&frames).map(|f| f.index).collect();
        assert!(
            idx.windows(2).all(|w| w[1] == w[0] + 1),
            "indices stay contiguous"
        );
    }

    /// Frames wait for word timings at most `word_wait_ms` of extra audio; words map to ids
    /// (PAD for silence, UNK for out-of-vocabulary) and change the motion.
    #[test]
    fn frames_wait_for_words_at_most_word_wait_ms() {
        let model = model();
        let (la, extra) = model.latency();
        let pcm = speech();
        let wait_ms = 200u32;
        let cfg = SessionConfig {
            word_wait_ms: wait_ms,
            ..Default::default()
        };
        let mut s = StreamSession::new(&model, cfg.clone()).expect("session");
        // No words: a frame comes out only after its look-ahead plus the wait.
        let mut emitted = 0u64;
        let mut received = 0u64;
        for chunk in pcm[..16000 * 2].chunks(160) {
            emitted += s.push_pcm(chunk).expect("push").len() as u64;
            received += chunk.len() as u64;
            let wait = wait_ms as u64 * 16;
            let ready = (0..)
                .take_while(|&i| frame_centre(i + la as u64) + extra as u64 + wait <= received)
                .count() as u64;
            assert_eq!(emitted, ready, "after {received} samples");
        }
        // Words covering the future release frames early; out-of-vocabulary words are UNK.
        let mut t = StreamSession::new(&model, cfg).expect("session");
        t.push_words(&[mambatalk_model::stream::session::Word {
            word: "hello".into(),
            start: 0.0,
            end: 5.0,
        }])
        .expect("words");
        let early = t.push_pcm(&pcm[..16000]).expect("push");
        let no_wait = (0..)
            .take_while(|&i| frame_centre(i + la as u64) + extra as u64 <= 16000)
            .count();
        assert_eq!(early.len(), no_wait, "words known: no waiting");
        assert!(
            t.push_words(&[mambatalk_model::stream::session::Word {
                word: "x".into(),
                start: 2.0,
                end: 1.0
            }])
            .is_err(),
            "end before start"
        );
        // end_utterance releases waiting frames.
        let released = s.end_utterance().expect("end utterance");
        assert!(!released.is_empty());
    }

    /// Held words are bounded: duplicates are ignored, words that ended are dropped as frames
    /// pass (so the memory is released), more than MAX_PENDING_WORDS is a clear error that
    /// takes nothing, and re-sending a message does not change the motion.
    #[test]
    fn words_are_deduplicated_bounded_and_released() {
        use mambatalk_model::ModelError;
        use mambatalk_model::stream::session::{MAX_PENDING_WORDS, Word};
        let mut cfg = ModelConfig::default_stream();
        cfg.generator.word_index_num = 8;
        cfg.words = vec![
            "hello".into(),
            "world".into(),
            "again".into(),
            "more".into(),
        ];
        let vocab = cfg.vocab_map();
        let model =
            StreamModel::from_var_builder(cfg, seeded_var_builder(3, DType::F32, &Device::Cpu))
                .expect("model");
        let pcm = speech();
        let words: Vec<Word> = (0..40)
            .map(|k| Word {
                word: ["hello", "world", "again", "zzz"][k % 4].into(),
                start: k as f64 * 0.1,
                end: k as f64 * 0.1 + 0.08,
            })
            .collect();
        let run = |repeats: usize| -> (Vec<Frame>, usize) {
            let mut s = StreamSession::new(
                &model,
                SessionConfig {
                    vocab: vocab.clone(),
                    ..Default::default()
                },
            )
            .expect("session");
            for _ in 0..repeats {
                s.push_words(&words).expect("words");
            }
            let held = s.pending_words();
            let mut f = s.push_pcm(&pcm[..16000 * 5]).expect("push");
            f.extend(s.finish().expect("finish"));
            (f, held)
        };
        let (once, held_once) = run(1);
        let (thrice, held_thrice) = run(3);
        assert_eq!(
            (held_once, held_thrice),
            (40, 40),
            "duplicates are not stored"
        );
        assert_eq!(once, thrice, "re-sent words change nothing");
        // The cap: a message that would exceed it is refused whole.
        let mut s = StreamSession::new(
            &model,
            SessionConfig {
                vocab: vocab.clone(),
                ..Default::default()
            },
        )
        .expect("session");
        let many: Vec<Word> = (0..MAX_PENDING_WORDS)
            .map(|k| Word {
                word: "more".into(),
                start: 100.0 + k as f64 * 0.01,
                end: 100.0 + k as f64 * 0.01 + 0.005,
            })
            .collect();
        s.push_words(&many).expect("up to the cap");
        let one_more = [Word {
            word: "more".into(),
            start: 500.0,
            end: 501.0,
        }];
        assert!(matches!(
            s.push_words(&one_more),
            Err(ModelError::TooManyWords {
                limit: MAX_PENDING_WORDS
            })
        ));
        assert_eq!(s.pending_words(), MAX_PENDING_WORDS, "nothing taken");
        s.push_words(&many[..10])
            .expect("duplicates at the cap are still ignored");
        // A word that ended before the next frame has no effect and is not held.
        let mut t = StreamSession::new(
            &model,
            SessionConfig {
                vocab: vocab.clone(),
                ..Default::default()
            },
        )
        .expect("session");
        t.push_pcm(&pcm[..16000 * 2]).expect("push");
        t.push_words(&[Word {
            word: "hello".into(),
            start: 0.0,
            end: 0.5,
        }])
        .expect("past word");
        assert_eq!(t.pending_words(), 0);
        // Words are released as frames pass them.
        let mut u = StreamSession::new(
            &model,
            SessionConfig {
                vocab,
                ..Default::default()
            },
        )
        .expect("session");
        u.push_words(&words).expect("words");
        u.push_pcm(&pcm[..16000 * 6]).expect("push");
        assert_eq!(u.pending_words(), 0, "ended words are dropped");
    }
}

#[test]
fn kv_cache_keeps_exactly_the_last_window_rows() {
    let mut cache = KvCache::new(3, 2);
    let bytes = cache.size_bytes();
    for i in 0..7 {
        let (k, v) = ([i as f32, 0.5], [10.0 + i as f32, -1.0]);
        cache.push(&k, &v).expect("push");
        assert_eq!(cache.len(), (i + 1).min(3));
    }
    // Rows 4, 5, 6 remain (in ring order), each key still paired with its value.
    let mut rows: Vec<(f32, f32)> = cache
        .keys()
        .chunks_exact(2)
        .zip(cache.values().chunks_exact(2))
        .map(|(k, v)| (k[0], v[0]))
        .collect();
    rows.sort_by(|a, b| a.0.total_cmp(&b.0));
    assert_eq!(rows, vec![(4.0, 14.0), (5.0, 15.0), (6.0, 16.0)]);
    assert_eq!(cache.size_bytes(), bytes, "the ring never grows");
    assert!(
        cache.push(&[1.0], &[1.0, 2.0]).is_err(),
        "rows of the wrong width are refused"
    );
}
