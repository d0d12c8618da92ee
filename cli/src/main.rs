//! The `anytop` command line: parses arguments and calls the library.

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
    /// Write a small generated BVH corpus (two rigs, four clips each) for demos and tests.
    Synth {
        /// Output folder.
        #[arg(long, short)]
        out: PathBuf,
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
    /// Hide the progress bar.
    #[arg(long)]
    quiet: bool,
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
    let cli = Cli::parse();
    let res = match cli.command {
        Command::Preprocess(a) => preprocess(a),
        Command::Augment(a) => augment(a),
        Command::Synth { out } => synth(out),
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

fn synth(out: PathBuf) -> Result<()> {
    let files = anytop::synth::write_corpus(&out)?;
    println!("{} generated BVH files in {}", files.len(), out.display());
    Ok(())
}
