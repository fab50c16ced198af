//! `stage1` / `stage2` / `all`: the configuration, the data, the initial weights, then each
//! stage in turn.

use anyhow::{Context, Result, bail};
use candle_core::Device;
use candle_nn::VarMap;
use mambatalk_model::config::ModelConfig;
use mambatalk_model::stream::frontend::FrontEnd;
use mambatalk_model::train::init;

use crate::args::{Args, StageArg};
use crate::checkpoint::{MODEL_FILE, STATE_FILE, State, build, copy_stage1, read_state};
use crate::data::{Data, load_data};
use crate::data_init::{set_decoder_biases, set_feature_stats, set_jaw_bias};
use crate::stage::{Ctx, run_stage};
use crate::summary::Summary;

/// Runs the stages `args` asks for. Logs go to stderr; the summary is returned.
pub fn run(args: &Args) -> Result<Summary> {
    if let Some(n) = args
        .threads
        .or((args.workers() > 1).then(|| args.workers()))
    {
        // Fails when a pool exists already (several runs in one process): keep that one.
        let _ = rayon::ThreadPoolBuilder::new()
            .num_threads(n.max(1))
            .build_global();
    }
    let log = |s: String| eprintln!("{s}");
    let dev = Device::Cpu;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let state = if args.resume {
        read_state(&args.out)?
    } else {
        None
    };
    if args.resume && state.is_none() {
        bail!("--resume: no {STATE_FILE} in {}", args.out.display());
    }
    let mut cfg = model_config(args)?;
    let window = args.window;
    let stride = args.stride.unwrap_or(window.div_ceil(4)).max(1);
    check_geometry(args, state.as_ref(), window, stride)?;
    let data = training_data(args, &mut cfg, state.as_ref(), (window, stride), &log)?;
    let mut varmap = VarMap::new();
    build(&cfg, &varmap, &dev)?;
    start_weights(args, state.as_ref(), &cfg, &data, &mut varmap, &dev, &log)?;
    let mut nets = build(&cfg, &varmap, &dev)?;
    let lookahead = cfg
        .generator
        .stream
        .as_ref()
        .map_or(0, |s| s.audio_lookahead);
    let ctx = Ctx {
        args,
        cfg: &cfg,
        dev: &dev,
        data: &data,
        window,
        stride,
        pad: feature_pad(&varmap)?,
        lookahead,
        workers: args.workers(),
        log: &log,
    };
    let stages: &[u8] = match args.stage {
        StageArg::Stage1 => &[1],
        StageArg::Stage2 => &[2],
        StageArg::All => &[1, 2],
    };
    let mut summaries = Vec::new();
    for &stage in stages {
        let resume = state.as_ref().filter(|s| s.stage == stage);
        if let Some(s) = state.as_ref().filter(|s| s.stage > stage) {
            log(format!(
                "stage {stage}: done (the checkpoint is in stage {})",
                s.stage
            ));
            continue;
        }
        if stage == 2 && resume.is_none() {
            // A fresh generator (the same values an `all` run started with) on the data's statistics.
            init::init_var_map(&varmap, args.seed, |n| n.starts_with("generator."))?;
            set_feature_stats(&mut varmap, &data, &dev)?;
            set_jaw_bias(&mut varmap, &data, &dev)?;
            nets = build(&cfg, &varmap, &dev)?;
        }
        summaries.push(run_stage(&ctx, stage, &varmap, &nets, resume)?);
    }
    Ok(Summary {
        stages: summaries,
        train_windows: data.train.len(),
        val_windows: data.val.len(),
        out: args.out.clone(),
    })
}

/// The model configuration: the checkpoint's when resuming or continuing it (`--config`, if
/// given, must equal it), else `--config`, else the default stream model.
fn model_config(args: &Args) -> Result<ModelConfig> {
    let ckpt = args.out.join(MODEL_FILE);
    let ckpt_cfg = ModelConfig::sidecar_path(&ckpt);
    let stage2_only = args.stage == StageArg::Stage2;
    let from_ckpt = args.resume || (stage2_only && args.init_from.is_none());
    if from_ckpt && ckpt_cfg.exists() {
        let c = ModelConfig::read_sidecar(&ckpt)?;
        if let Some(path) = &args.config {
            let given: ModelConfig = serde_json::from_str(&std::fs::read_to_string(path)?)?;
            if given != c {
                bail!(
                    "--config differs from the checkpoint's {}",
                    ckpt_cfg.display()
                );
            }
        }
        Ok(c)
    } else if let Some(path) = &args.config {
        serde_json::from_str(
            &std::fs::read_to_string(path)
                .with_context(|| format!("reading {}", path.display()))?,
        )
        .with_context(|| format!("parsing {}", path.display()))
    } else {
        Ok(ModelConfig::default_stream())
    }
}

/// A resumed run must keep the batch geometry and the seed of its checkpoint.
fn check_geometry(args: &Args, state: Option<&State>, window: usize, stride: usize) -> Result<()> {
    if let Some(s) = state
        && (s.batch != args.batch
            || s.window != window
            || s.stride != stride
            || s.seed != args.seed)
    {
        bail!(
            "--resume with batch {} window {window} stride {stride} seed {}, the checkpoint has {} {} {} {}",
            args.batch,
            args.seed,
            s.batch,
            s.window,
            s.stride,
            s.seed
        );
    }
    Ok(())
}

/// Loads the takes with the model's front end; `--words` stores the training spans'
/// vocabulary in `cfg` (a resumed word model keeps its own).
fn training_data(
    args: &Args,
    cfg: &mut ModelConfig,
    state: Option<&State>,
    (window, stride): (usize, usize),
    log: &dyn Fn(String),
) -> Result<Data> {
    let front = FrontEnd::new(cfg.front_end())?;
    let known = if state.is_some() {
        cfg.words.clone()
    } else {
        Vec::new()
    };
    let data = load_data(args, &front, window, stride, &known, log)?;
    if args.words {
        cfg.words = data.vocab.clone();
        cfg.generator.word_index_num = 4 + cfg.words.len();
        log(format!(
            "words: a vocabulary of {} words from the training spans",
            cfg.words.len()
        ));
    }
    log(format!(
        "data: {} takes, {} training windows of {window} frames, {} validation windows of {}",
        data.clips.len(),
        data.train.len(),
        data.val.len(),
        data.val_len
    ));
    Ok(data)
}

/// The weights a run starts from: the checkpoint in `--out` (resuming, or stage 2 alone), else
/// the seeded initialisation with the data's statistics; then `--init-from`'s stage-1
/// networks on a fresh run.
fn start_weights(
    args: &Args,
    state: Option<&State>,
    cfg: &ModelConfig,
    data: &Data,
    varmap: &mut VarMap,
    dev: &Device,
    log: &dyn Fn(String),
) -> Result<()> {
    let model_path = args.out.join(MODEL_FILE);
    let stage2_only = args.stage == StageArg::Stage2;
    if state.is_some() || (stage2_only && args.init_from.is_none()) {
        if !model_path.exists() {
            bail!(
                "{} is missing (stage 2 needs the stage-1 networks: run stage1 first)",
                model_path.display()
            );
        }
        varmap
            .load(&model_path)
            .with_context(|| format!("loading {}", model_path.display()))?;
    } else {
        init::init_var_map(varmap, args.seed, |_| true)?;
        set_feature_stats(varmap, data, dev)?;
        if !args.no_data_init {
            set_decoder_biases(varmap, cfg, data, dev)?;
        }
    }
    if let Some(src) = args.init_from.as_ref().filter(|_| state.is_none()) {
        copy_stage1(varmap, src)?;
        log(format!("stage-1 networks from {}", src.display()));
    }
    Ok(())
}

/// Feature rows past a take's end: the model's feature mean (zeros once normalised).
fn feature_pad(varmap: &VarMap) -> Result<Vec<f32>> {
    let data = varmap
        .data()
        .lock()
        .map_err(|_| anyhow::anyhow!("poisoned var map"))?;
    let mean = data
        .get("generator.audio_pre_encoder_face.norm.mean")
        .context("the model has no audio feature statistics")?;
    Ok(mean.as_tensor().to_vec1::<f32>()?)
}
