//! The `anytop` command line: parses arguments and calls the library.

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use std::path::PathBuf;

#[derive(Parser)]
#[command(name = "anytop", version, about = "Character animation diffusion for skeletons of any topology (AnyTop)")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// BVH folders or files -> processed dataset (13-feature motions + skeleton conditions).
    Preprocess(PreprocessArgs),
    /// Joint removal / insertion variants of a processed dataset.
    Augment(AugmentArgs),
    /// Train the denoiser on a processed dataset.
    Train(TrainArgs),
    /// Generate motion for a skeleton (trained on, or any BVH rig) and write .npy + .bvh.
    Sample(SampleArgs),
    /// The paper's benchmark metrics (coverage, diversity) of generated clips against ground truth.
    Eval(EvalArgs),
    /// Write a small generated BVH corpus (two rigs, four clips each) for demos and tests.
    Synth {
        /// Output folder.
        #[arg(long, short)]
        out: PathBuf,
        /// Also write a quadruped walk, a rig not in the corpus, to this BVH file.
        #[arg(long)]
        unseen: Option<PathBuf>,
    },
}

#[derive(clap::Args)]
struct PreprocessArgs {
    /// BVH folder(s) or file(s): a folder per skeleton, a folder of such folders, or `<rig>__<clip>.bvh` files.
    #[arg(long, short, required = true, num_args = 1..)]
    input: Vec<PathBuf>,
    /// Output dataset directory (replaced atomically if it already holds a dataset).
    #[arg(long, short)]
    out: PathBuf,
    /// Rest-pose BVH (default: a file named *tpos*, else an idle clip, else the first file).
    #[arg(long)]
    rest_pose: Option<PathBuf>,
    /// Face joints: RIGHT_HIP LEFT_HIP RIGHT_SHOULDER LEFT_SHOULDER (default: detected by name).
    #[arg(long, num_args = 4, value_names = ["RH", "LH", "RS", "LS"])]
    face_joints: Option<Vec<String>>,
    /// A recipe file (data-recipes/*.json) with per-skeleton rest poses, face and foot joints.
    #[arg(long)]
    recipe: Option<PathBuf>,
    /// Resample clips to this frame rate (default: keep the source rate, as the reference does).
    #[arg(long)]
    fps: Option<f64>,
    /// Clip graph distances at this many hops.
    #[arg(long, default_value_t = anytop::skeleton::DEFAULT_D_MAX)]
    d_max: usize,
    /// Skeleton name when the inputs form one skeleton (default: the folder name or the `<rig>__` prefix).
    #[arg(long)]
    name: Option<String>,
    /// Compute and cache joint-name embeddings with this encoder (minilm[:DIR], t5:DIR, hash-ngram[:DIM]);
    /// `train` with the same encoder reuses them.
    #[arg(long)]
    text_encoder: Option<String>,
    /// Hide the progress bar.
    #[arg(long)]
    quiet: bool,
}

#[derive(clap::Args)]
struct TrainArgs {
    /// Processed dataset (from `anytop preprocess`).
    #[arg(long)]
    data: PathBuf,
    /// Run directory (checkpoints, config, log).
    #[arg(long, short)]
    out: PathBuf,
    /// Model and schedule sizes: paper, cpu-small or tiny.
    #[arg(long, default_value = "cpu-small")]
    preset: String,
    /// Total optimisation steps (default: the preset's).
    #[arg(long)]
    steps: Option<u64>,
    /// Batch size (default: the preset's).
    #[arg(long)]
    batch_size: Option<usize>,
    /// Random seed (default 10, as the reference).
    #[arg(long)]
    seed: Option<u64>,
    /// Save a checkpoint every N steps (default: the preset's).
    #[arg(long)]
    save_every: Option<u64>,
    /// Joint-name encoder: minilm[:DIR] (weights from `make data-minilm`, default models/minilm) or the
    /// weight-free hash-ngram[:DIM].
    #[arg(long, default_value = "minilm")]
    text_encoder: String,
    /// Continue the run in --out from its last checkpoint.
    #[arg(long)]
    resume: bool,
    /// Skeletons to leave out of training (comma-separated), e.g. to sample them as unseen rigs later.
    #[arg(long, value_delimiter = ',')]
    hold_out: Vec<String>,
    /// Run on the first CUDA GPU (needs a build with `--features cuda`).
    #[arg(long)]
    cuda: bool,
    /// Hide the progress bar.
    #[arg(long)]
    quiet: bool,
}

#[derive(clap::Args)]
struct SampleArgs {
    /// Run directory written by `anytop train`.
    #[arg(long)]
    model: PathBuf,
    /// A skeleton of the checkpoint (by name) or a BVH file of any rig.
    #[arg(long)]
    skeleton: String,
    /// Frames per sample.
    #[arg(long, default_value_t = 120)]
    frames: usize,
    /// Number of samples (generated in one batch).
    #[arg(long, default_value_t = 3)]
    num: usize,
    #[arg(long, default_value_t = 10)]
    seed: u64,
    /// Denoising steps: fewer than the checkpoint's 100 uses a respaced schedule (faster; not the paper's).
    #[arg(long)]
    steps: Option<usize>,
    /// Output folder.
    #[arg(long, short)]
    out: PathBuf,
    /// Normalisation statistics of this checkpoint skeleton (for a rig given only as a rest pose).
    #[arg(long)]
    stats_from: Option<String>,
    /// Face joints of a BVH rig: RIGHT_HIP LEFT_HIP RIGHT_SHOULDER LEFT_SHOULDER (default: by name).
    #[arg(long, num_args = 4)]
    face_joints: Option<Vec<String>>,
    #[arg(long)]
    cuda: bool,
    #[arg(long)]
    quiet: bool,
}

#[derive(clap::Args)]
struct EvalArgs {
    /// Ground truth: a processed dataset, or a folder of (F, J, 13) .npy clips named <skeleton>_*.npy.
    #[arg(long)]
    gt: PathBuf,
    /// Folder of generated (F, J, 13) .npy clips named <skeleton>_*.npy (as `anytop sample` writes).
    #[arg(long)]
    gen: PathBuf,
    /// A benchmark file: one skeleton name per line.
    #[arg(long, conflicts_with = "skeletons")]
    benchmark: Option<PathBuf>,
    /// Comma-separated skeleton names (default: every skeleton with generated files).
    #[arg(long, value_delimiter = ',')]
    skeletons: Option<Vec<String>>,
    /// loc (root-relative positions) or rot (6D rotations, geodesic).
    #[arg(long, default_value = "loc")]
    mode: String,
    /// Seed of the official draws (NumPy legacy + CPython random, as `fixseed`).
    #[arg(long, default_value_t = 10)]
    seed: u64,
    #[arg(long, default_value_t = 10)]
    repetitions: usize,
    /// Use recorded draws (the reference's rng_draws.json format) instead of --seed.
    #[arg(long)]
    rng_draws: Option<PathBuf>,
    /// Also write the metrics as JSON ({skeleton|FINAL: {metric: {mean, std}}}).
    #[arg(long)]
    json: Option<PathBuf>,
}

#[derive(clap::Args)]
struct AugmentArgs {
    /// Processed dataset to augment.
    #[arg(long)]
    data: PathBuf,
    /// Output dataset directory (originals plus variants).
    #[arg(long, short)]
    out: PathBuf,
    /// Variants per skeleton.
    #[arg(long, default_value_t = 2)]
    variants: usize,
    /// Random seed.
    #[arg(long, default_value_t = 10)]
    seed: u64,
    /// Which augmentations: remove, add or both.
    #[arg(long, default_value = "both")]
    kind: String,
}

fn main() {
    // keep freed memory instead of returning it to the OS: big tensors are reallocated every step,
    // and fresh pages cost more than the arithmetic (rust-stack.md)
    unsafe { libmimalloc_sys::mi_option_set(15 /* mi_option_purge_delay */, -1) };
    let cli = Cli::parse();
    let res = match cli.command {
        Command::Preprocess(a) => preprocess(a),
        Command::Augment(a) => augment(a),
        Command::Synth { out, unseen } => synth(out, unseen),
        Command::Train(a) => train(a),
        Command::Sample(a) => sample(a),
        Command::Eval(a) => eval(a),
    };
    if let Err(e) = res {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

fn preprocess(a: PreprocessArgs) -> Result<()> {
    let mut opts = anytop::dataset::PreprocessOptions::new(a.input, a.out);
    opts.rest_pose = a.rest_pose;
    opts.face_joints = a.face_joints.map(|v| [v[0].clone(), v[1].clone(), v[2].clone(), v[3].clone()]);
    if let Some(r) = &a.recipe {
        opts.recipe = Some(anytop::dataset::Recipe::load(r)?);
        opts.recipe_path = Some(r.clone());
    }
    opts.fps = a.fps;
    opts.d_max = a.d_max;
    opts.progress = !a.quiet;
    opts.name = a.name;
    opts.text_encoder = a.text_encoder.as_deref().map(anytop::text::TextEncoder::parse).transpose()?;
    let t = std::time::Instant::now();
    let s = anytop::dataset::preprocess(&opts).context("preprocess failed")?;
    println!("{:<24} {:>6} {:>6} {:>8} {:>7}", "skeleton", "joints", "clips", "frames", "fps");
    for k in &s.skeletons {
        println!("{:<24} {:>6} {:>6} {:>8} {:>7.2}", k.name, k.joints, k.clips, k.frames, k.fps);
    }
    let clips: usize = s.skeletons.iter().map(|k| k.clips).sum();
    let frames: usize = s.skeletons.iter().map(|k| k.frames).sum();
    println!("{} skeletons, {clips} clips, {frames} frames, {} warnings, {:.2} s", s.skeletons.len(), s.warnings.len(), t.elapsed().as_secs_f64());
    for w in &s.warnings {
        eprintln!("warning: {w}");
    }
    println!("dataset written to {}", s.out.display());
    Ok(())
}

fn augment(a: AugmentArgs) -> Result<()> {
    let kinds = match a.kind.as_str() {
        "both" => vec![anytop::augment::Kind::Remove, anytop::augment::Kind::Add],
        "remove" => vec![anytop::augment::Kind::Remove],
        "add" => vec![anytop::augment::Kind::Add],
        k => anyhow::bail!("--kind must be remove, add or both, not '{k}'"),
    };
    let s = anytop::augment::augment_dataset(&a.data, &a.out, a.variants, &kinds, a.seed).context("augment failed")?;
    for line in &s {
        println!("{line}");
    }
    println!("augmented dataset written to {}", a.out.display());
    Ok(())
}

fn synth(out: PathBuf, unseen: Option<PathBuf>) -> Result<()> {
    let files = anytop::synth::write_corpus(&out)?;
    println!("{} generated BVH files in {}", files.len(), out.display());
    if let Some(u) = unseen {
        anytop::bvh::write_bvh(&anytop::synth::unseen_rig_clip(), &u)?;
        println!("unseen rig: {}", u.display());
    }
    Ok(())
}

fn device(cuda: bool) -> Result<anytop::candle_core::Device> {
    if cuda {
        anytop::candle_core::Device::new_cuda(0).context("no CUDA device (build with `--features cuda` on a machine with a GPU)")
    } else {
        Ok(anytop::candle_core::Device::Cpu)
    }
}

fn train(a: TrainArgs) -> Result<()> {
    let opts = anytop::train::TrainOptions {
        data: a.data,
        out: a.out.clone(),
        preset: a.preset,
        steps: a.steps,
        batch_size: a.batch_size,
        seed: a.seed,
        save_every: a.save_every,
        text_encoder: anytop::text::TextEncoder::parse(&a.text_encoder)?,
        resume: a.resume,
        progress: !a.quiet,
        device: device(a.cuda)?,
        hold_out: a.hold_out,
    };
    let r = anytop::train::train(&opts).context("train failed")?;
    println!(
        "{} at step {}: loss {:.4} -> {:.4}, {:.2} steps/s; run in {}",
        if r.interrupted { "interrupted (checkpoint saved; continue with --resume)" } else { "done" },
        r.step,
        r.first_loss,
        r.last_loss,
        r.steps_per_second,
        a.out.display()
    );
    Ok(())
}

fn sample(a: SampleArgs) -> Result<()> {
    let opts = anytop::sample::SampleOptions {
        model: a.model,
        skeleton: a.skeleton,
        frames: a.frames,
        num: a.num,
        seed: a.seed,
        steps: a.steps,
        out: a.out.clone(),
        stats_from: a.stats_from,
        face_joints: a.face_joints.map(|v| [v[0].clone(), v[1].clone(), v[2].clone(), v[3].clone()]),
        progress: !a.quiet,
        device: device(a.cuda)?,
    };
    let r = anytop::sample::sample(&opts).context("sample failed")?;
    for w in &r.warnings {
        eprintln!("warning: {w}");
    }
    println!("statistics: {}", r.stats_source);
    for f in &r.files {
        println!("{}", f.display());
    }
    Ok(())
}

fn eval(a: EvalArgs) -> Result<()> {
    use anytop::eval::metrics::Mode;
    let mode = match a.mode.as_str() {
        "loc" => Mode::Loc,
        "rot" => Mode::Rot,
        m => anyhow::bail!("--mode must be loc or rot, not '{m}'"),
    };
    let skeletons = match (&a.benchmark, a.skeletons) {
        (Some(b), _) => {
            let text = std::fs::read_to_string(b).with_context(|| format!("{}", b.display()))?;
            Some(text.lines().map(str::trim).filter(|l| !l.is_empty() && !l.starts_with('#')).map(String::from).collect())
        }
        (None, s) => s,
    };
    let opts = anytop::eval::EvalOptions { gt: a.gt, gen: a.gen, skeletons, mode, seed: a.seed, repetitions: a.repetitions, draws: a.rng_draws };
    let t = std::time::Instant::now();
    let r = anytop::eval::evaluate(&opts).context("eval failed")?;
    for w in &r.warnings {
        eprintln!("warning: {w}");
    }
    print!("{}", anytop::eval::format_table(&r));
    println!("({} skeletons, {:.2} s)", r.order.len(), t.elapsed().as_secs_f64());
    if let Some(j) = a.json {
        let text = serde_json::to_string_pretty(&anytop::eval::to_json(&r))?;
        anytop::io::write_atomic(&j, text.as_bytes())?;
        println!("metrics written to {}", j.display());
    }
    Ok(())
}
