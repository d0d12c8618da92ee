//! The `anytop` command line: parses arguments and calls the library.

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

mod bars;

use anyhow::{bail, Context, Result};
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
    /// Several processed datasets -> one (each corpus preprocessed with its own recipe, then merged).
    Merge(MergeArgs),
    /// Train the denoiser on a processed dataset.
    Train(TrainArgs),
    /// Generate motion for a skeleton (trained on, or any BVH rig) and write .npy + .bvh.
    Sample(SampleArgs),
    /// Diffusion features of a clip; joint or frame correspondence between two clips.
    Dift(DiftArgs),
    /// Temporal segmentation of a clip (diffusion features, PCA, k-means).
    Segment(SegmentArgs),
    /// Edit a clip: in-betweening or regenerating a body part, keeping the rest exactly.
    Inpaint(InpaintArgs),
    /// Skinned glTF/GLB files -> one BVH per animation clip (<rig>__<clip>.bvh).
    Import(ImportArgs),
    /// Draw a BVH or a feature clip as an animated stick-figure GIF (several side by side with --compare).
    Render(RenderArgs),
    /// The paper's benchmark metrics (coverage, diversity) of generated clips against ground truth.
    Eval(EvalArgs),
    /// Denoising loss of a trained model on each skeleton of a processed dataset (seen and held out).
    Loss(LossArgs),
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
    #[arg(long, value_parser = fps_value)]
    fps: Option<f64>,
    /// Clip graph distances at this many hops.
    #[arg(long, default_value_t = anytop::skeleton::DEFAULT_D_MAX, value_parser = count::<1, 10_000>)]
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
    /// Model and schedule sizes.
    #[arg(long, value_enum, default_value_t = PresetArg::CpuSmall)]
    preset: PresetArg,
    /// Total optimisation steps (default: the preset's).
    #[arg(long, value_parser = count64::<1, { anytop::train::MAX_STEPS }>)]
    steps: Option<u64>,
    /// Batch size (default: the preset's); with --resume, the run continues with this one.
    #[arg(long, value_parser = count::<1, { anytop::train::MAX_BATCH }>)]
    batch_size: Option<usize>,
    /// Random seed (default 10, as the reference).
    #[arg(long)]
    seed: Option<u64>,
    /// Save a checkpoint every N steps (default: the preset's; with --resume, from now on).
    #[arg(long, value_parser = count64::<1, { anytop::train::MAX_STEPS }>)]
    save_every: Option<u64>,
    /// Base learning rate (default: the preset's); with --resume, the run continues with this one.
    #[arg(long)]
    lr: Option<f64>,
    /// Frame positions of the training crops in the temporal positional encoding: `crop` (the crop's frames
    /// in its clip, as the reference; the default) or `random` (uniform within a sampled 120-frame window;
    /// experimental, measured worse: docs/deviations.md); with --resume, the run continues with this one.
    #[arg(long, value_enum)]
    frame_positions: Option<FramePositionsArg>,
    /// Give the temporal attention a learned bias per head and frame offset (not in the paper; starts at
    /// zero). With --resume, turns it on for a run that has none: the run continues from the same function.
    #[arg(long)]
    temporal_relative_bias: bool,
    /// Self-conditioning: the network also sees its previous estimate of the motion (not in the paper;
    /// docs/deviations.md). With --resume, turns it on for a run that has none (it starts at zero).
    #[arg(long)]
    self_condition: bool,
    /// Predict x0 as sqrt(ᾱ_t)·x_t + sqrt(1−ᾱ_t)·F (the network learns the rest of the noisy input; not in
    /// the paper, see docs/deviations.md). Chosen when a run starts.
    #[arg(long)]
    x0_skip: bool,
    /// Weight of each sample's x0 MSE by its noise level: `uniform` (the reference; the default) or `v`
    /// (1 / (1 − ᾱ_t): the MSE of the skip network's own output, for use with --x0-skip); with --resume,
    /// the run continues with this one.
    #[arg(long, value_enum)]
    loss_weighting: Option<LossWeightingArg>,
    /// Cut full crops from looping clips (a walk, gallop or idle cycle: the clip ends where it starts),
    /// wrapping past their end with the heading carried on, instead of crops as short as the clip (not in
    /// the paper, see docs/deviations.md). With --resume, turns it on for a run that has it off.
    #[arg(long)]
    loop_crops: bool,
    /// Let a crop run on into further clips of its rig that start where its clip ends (a game rig's idles,
    /// attacks and hit reactions share one stance; each clip turned to carry the heading on), so that
    /// actions are trained at every position of the sample window (not in the paper, see
    /// docs/deviations.md). With --resume, turns it on for a run that has it off.
    #[arg(long)]
    chain_clips: bool,
    /// Dropout probability in the network while training (default: the preset's, 0.1 as the reference;
    /// 0 gives the training rigs a little more coverage but loses unseen rigs, see docs/deviations.md); with
    /// --resume, the run continues with this one.
    #[arg(long)]
    dropout: Option<f32>,
    /// How a skeleton's clip is picked for each training crop (every skeleton stays equally likely): `uniform`
    /// (every clip alike, as the reference; the default), `frames` (in proportion to the clip's length, so
    /// a skeleton's long clips are trained on as much as their share of its motion) or `sqrt-frames` (in
    /// proportion to the square root of its length: between the two); with --resume, the run continues with
    /// this one.
    #[arg(long, value_enum)]
    clip_sampling: Option<ClipSamplingArg>,
    /// How a new run normalises the root's height and heading: `pooled` (their groups' std pooled with the
    /// channels that never vary, as the reference; the default) or `own` (by their own spread, 3x the stored
    /// std, so they stay within the range of the other channels; docs/deviations.md). Fixed for the life of
    /// a run.
    #[arg(long, value_enum)]
    root_std: Option<RootStdArg>,
    /// Steps of a new run's cosine noise schedule (default 100, as the reference). More steps train noise
    /// levels between the reference's last two (its top step jumps from log-SNR -8.3 to -15.2), where a
    /// sample decides which motion it becomes; measured no help on its own (docs/deviations.md). With
    /// --resume, more steps than the run's refine its schedule: the network is shown each new step as the
    /// old schedule's (fractional) timestep of the same noise level, and trains on from there; fewer are
    /// refused. `dift --t` counts steps of the run's schedule.
    #[arg(long, value_parser = count::<2, 100_000>)]
    diffusion_steps: Option<usize>,
    /// Train without the online topology augmentation (joint removal and insertion, on by default as the
    /// reference): for a model of known rigs only, or an ablation. With --resume, the run continues so.
    #[arg(long, overrides_with = "augment")]
    no_augment: bool,
    /// With --resume: turn the online augmentation back on for a run trained with --no-augment.
    #[arg(long, overrides_with = "no_augment")]
    augment: bool,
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
    #[command(flatten)]
    compute: ComputeArgs,
    /// Hide the progress bar.
    #[arg(long)]
    quiet: bool,
}

/// How `sample` and `inpaint` denoise.
#[derive(clap::Args)]
struct DenoiseArgs {
    /// Denoising steps: fewer than the checkpoint's schedule (100 steps unless trained with
    /// --diffusion-steps) use a respaced schedule (default: for `sample` 25 with ddim and the full schedule
    /// with ddpm; for `inpaint` the full schedule).
    #[arg(long, value_parser = count::<1, 100_000>)]
    steps: Option<usize>,
    /// How each denoising step draws x_{t-1}: `ddim` (Song et al. 2021, its fresh noise scaled by --eta;
    /// `sample`'s default: on the shipped model it covers more of the real motion than ddpm, in a quarter of
    /// the time) or `ddpm` (ancestral, the paper's protocol over the full schedule; `inpaint`'s default:
    /// smoother seams).
    #[arg(long, value_enum)]
    sampler: Option<SamplerArg>,
    /// Which timesteps a schedule of fewer steps than the checkpoint's keeps: `uniform` (evenly spaced, the
    /// reference's respacing; the default) or `log-snr` (as evenly spaced in log signal-to-noise ratio as whole
    /// steps allow, every step at the top of the schedule: samples less drawn to the clips nearest the rig's
    /// average, more motion on the seen rigs, less coverage over all rigs with the shipped model;
    /// docs/deviations.md).
    #[arg(long, value_enum, default_value = "uniform")]
    spacing: SpacingArg,
    /// DDIM's noise scale: 0 draws no fresh noise after the start (deterministic), 1 the ancestral
    /// sampler's variance. Only with --sampler ddim.
    #[arg(long)]
    eta: Option<f64>,
    /// Autoguidance (not in the paper): guide each denoising step away from this weaker model of the same
    /// data and units (a run folder: e.g. the same run early in its training), by --guide-weight.
    #[arg(long)]
    guide_model: Option<PathBuf>,
    /// With --guide-model: x0 = x0_weak + W (x0 - x0_weak); 1 is the model alone.
    #[arg(long, default_value_t = 2.0, requires = "guide_model")]
    guide_weight: f32,
}

impl DenoiseArgs {
    /// `--guide-model DIR --guide-weight W`.
    fn guide(&self) -> Option<(PathBuf, f32)> {
        self.guide_model.clone().map(|m| (m, self.guide_weight))
    }

    /// The sampler asked for, else `default`.
    fn sampler(&self, default: SamplerArg) -> Result<anytop::diffusion::Sampler> {
        match (self.sampler.unwrap_or(default), self.eta) {
            (SamplerArg::Ddpm, None) => Ok(anytop::diffusion::Sampler::Ddpm),
            (SamplerArg::Ddpm, Some(_)) => bail!("--eta is DDIM's noise scale: use it with --sampler ddim"),
            (SamplerArg::Ddim, eta) => Ok(anytop::diffusion::Sampler::Ddim { eta: eta.unwrap_or(0.0) }),
        }
    }
}

#[derive(clap::Args)]
struct SampleArgs {
    /// A skeleton of the checkpoint (by name), a BVH or glTF / GLB file of any rig (a glTF rig also gets
    /// <stem>_animated.glb: its file with the clip added as an animation), or a folder of a rig's BVH clips
    /// (its statistics from all of them: closer to the training data's than one clip's).
    #[arg(long)]
    skeleton: String,
    /// Frames per sample.
    #[arg(long, default_value_t = 120, value_parser = count::<2, { anytop::sample::MAX_FRAMES as u64 }>)]
    frames: usize,
    /// Number of samples (one batch; a clip longer than one window continues each sample in its own pass).
    #[arg(long, default_value_t = 3, value_parser = count::<1, { anytop::sample::MAX_SAMPLES as u64 }>)]
    num: usize,
    #[command(flatten)]
    denoise: DenoiseArgs,
    /// Output folder.
    #[arg(long, short)]
    out: PathBuf,
    /// Normalisation statistics of this checkpoint skeleton (for a rig given only as a rest pose).
    #[arg(long)]
    stats_from: Option<String>,
    /// Face joints of a BVH rig: RIGHT_HIP LEFT_HIP RIGHT_SHOULDER LEFT_SHOULDER (default: by name).
    #[arg(long, num_args = 4)]
    face_joints: Option<Vec<String>>,
    /// Also write a stick-figure GIF preview per sample.
    #[arg(long)]
    preview: bool,
    /// Also write <stem>_on_rig.bvh: the clip on the given BVH rig's own header, units and facing.
    #[arg(long)]
    original_units: bool,
    #[command(flatten)]
    run: InferenceArgs,
    /// Pin the feet where the generated contact channel marks them planted (the slide they share moves the
    /// body's path, the rest is IK on the legs with short blends), before writing (the default).
    #[arg(long, overrides_with = "no_clean_feet")]
    clean_feet: bool,
    /// Write the clips as generated, feet unpinned.
    #[arg(long, overrides_with = "clean_feet")]
    no_clean_feet: bool,
    /// With the foot clean-up, keep the body's path as generated (root motion as the model made it): the feet
    /// are held by IK on the legs alone.
    #[arg(long)]
    keep_root_path: bool,
    #[arg(long)]
    quiet: bool,
}

/// How a clip's skeleton is found (shared by dift, segment, inpaint).
#[derive(clap::Args, Clone)]
struct ClipSkeletonArgs {
    /// Skeleton of the .npy input(s): a name known to the model or to --data, or a BVH of the rig
    /// (default: from the file name; a BVH input is its own rig).
    #[arg(long)]
    skeleton: Option<String>,
    /// A processed dataset where skeleton names are also looked up (e.g. a rig held out of training).
    #[arg(long)]
    data: Option<PathBuf>,
    /// Normalisation statistics of this model skeleton.
    #[arg(long)]
    stats_from: Option<String>,
    /// Rest-pose BVH for BVH inputs (default: the preprocess rules on the input itself).
    #[arg(long)]
    rest_pose: Option<PathBuf>,
    /// Face joints of a BVH rig: RIGHT_HIP LEFT_HIP RIGHT_SHOULDER LEFT_SHOULDER (default: by name).
    #[arg(long, num_args = 4)]
    face_joints: Option<Vec<String>>,
}

impl ClipSkeletonArgs {
    fn spec(&self, skeleton: Option<String>) -> anytop::inference::SkeletonSpec {
        anytop::inference::SkeletonSpec {
            skeleton: skeleton.or_else(|| self.skeleton.clone()).unwrap_or_default(),
            data: self.data.clone(),
            stats_from: self.stats_from.clone(),
            face_joints: self.face_joints.as_ref().map(|v| [v[0].clone(), v[1].clone(), v[2].clone(), v[3].clone()]),
            rest_pose: self.rest_pose.clone(),
        }
    }
}

#[derive(clap::Args)]
struct DiftArgs {
    /// The clip (.npy features or .bvh) whose features are written; the target of a correspondence.
    #[arg(long, alias = "input", required = true, num_args = 1..)]
    tgt: Vec<PathBuf>,
    /// Reference clip of a correspondence.
    #[arg(long = "ref")]
    reference: Vec<PathBuf>,
    /// Skeleton of the reference .npy (default: from its file name).
    #[arg(long)]
    ref_skeleton: Option<String>,
    /// joints (cosine of temporal means) or frames (cosine of joint means).
    #[arg(long, value_enum)]
    correspond: Option<CorrespondArg>,
    /// Diffusion step (default: 2 for joints, 3 for frames, as the paper).
    #[arg(long, value_parser = count::<0, 100_000>)]
    t: Option<usize>,
    /// Layer (default: 0 for joints, 1 for frames, as the paper).
    #[arg(long, value_parser = count::<0, 1_000>)]
    layer: Option<usize>,
    /// With --correspond joints: GIFs of both clips, target bones coloured by their matched reference chain.
    #[arg(long)]
    preview: bool,
    #[command(flatten)]
    skel: ClipSkeletonArgs,
    /// Output folder.
    #[arg(long, short)]
    out: PathBuf,
    #[command(flatten)]
    run: InferenceArgs,
}

#[derive(clap::Args)]
struct SegmentArgs {
    /// Clip(s) of one skeleton (.npy features or .bvh); several are concatenated in time.
    #[arg(long, required = true, num_args = 1..)]
    input: Vec<PathBuf>,
    /// Number of clusters.
    #[arg(long, default_value_t = 3, value_parser = count::<1, 100_000>)]
    k: usize,
    /// PCA dimensions before k-means.
    #[arg(long, default_value_t = 8, value_parser = count::<1, 10_000>)]
    pca: usize,
    /// k-means++ restarts (the lowest inertia wins).
    #[arg(long, default_value_t = 10, value_parser = count::<1, 10_000>)]
    restarts: usize,
    /// Diffusion step of the features.
    #[arg(long, default_value_t = 3, value_parser = count::<0, 100_000>)]
    t: usize,
    /// Layer of the features.
    #[arg(long, default_value_t = 1, value_parser = count::<0, 1_000>)]
    layer: usize,
    #[command(flatten)]
    skel: ClipSkeletonArgs,
    #[arg(long, short)]
    out: PathBuf,
    #[command(flatten)]
    run: InferenceArgs,
}

#[derive(clap::Args)]
struct InpaintArgs {
    /// Clip(s) of one skeleton (.npy features or .bvh); several are concatenated in time.
    #[arg(long, required = true, num_args = 1..)]
    input: Vec<PathBuf>,
    /// inbetween (keep the start and the end) or body-part (regenerate the subtrees of --joints).
    #[arg(long, value_enum)]
    mode: InpaintModeArg,
    /// In-betweening: frames before this fraction of the clip are kept.
    #[arg(long, default_value_t = 0.25, value_parser = fraction)]
    keep_prefix: f64,
    /// In-betweening: frames from this fraction on are kept.
    #[arg(long, default_value_t = 0.75, value_parser = fraction)]
    keep_suffix: f64,
    /// In-betweening: frames over which the generated middle is eased onto the kept motion at each seam
    /// (0: the model's output unchanged, which may jump at the seams).
    #[arg(long, default_value_t = anytop::inpaint::DEFAULT_EASE_FRAMES, value_parser = count::<0, 1000>)]
    ease_frames: usize,
    /// In-betweening: let the kept end follow the root path generated for the middle (by default the
    /// middle's path is bent so that the kept end stays where the input has it).
    #[arg(long)]
    free_end: bool,
    /// Body-part editing: root joint(s) of the regenerated part, by name.
    #[arg(long, num_args = 1..)]
    joints: Vec<String>,
    /// Number of edits (one batch; a clip longer than one window continues each edit in its own pass).
    #[arg(long, default_value_t = 1, value_parser = count::<1, { anytop::sample::MAX_SAMPLES as u64 }>)]
    num: usize,
    #[command(flatten)]
    denoise: DenoiseArgs,
    #[command(flatten)]
    skel: ClipSkeletonArgs,
    #[arg(long, short)]
    out: PathBuf,
    #[command(flatten)]
    run: InferenceArgs,
    #[arg(long)]
    quiet: bool,
}

#[derive(clap::Args)]
struct ImportArgs {
    /// .glb / .gltf files (skinned, with animation clips).
    #[arg(required = true, num_args = 1..)]
    input: Vec<PathBuf>,
    /// Output folder for the BVH files.
    #[arg(long, short)]
    out: PathBuf,
    /// Sampling rate of the clips (default: each clip's own keyframe rate).
    #[arg(long, value_parser = fps_value)]
    fps: Option<f64>,
    /// Position scale (glTF metres x 100 = centimetres, as the converted Quaternius corpus).
    #[arg(long, default_value_t = 100.0, value_parser = scale_value)]
    scale: f64,
    /// Keep skin joints that deform nothing (IK / pole targets).
    #[arg(long)]
    keep_helpers: bool,
}

#[derive(clap::Args)]
struct RenderArgs {
    /// A .bvh, or an (F, J, 13) .npy feature clip (then --skeleton is needed, unless it lies in a dataset's
    /// motions/ folder).
    input: PathBuf,
    /// Output GIF.
    #[arg(long, short)]
    out: PathBuf,
    /// More clips drawn beside the first, in one GIF at the same camera scale (e.g. a real clip to judge a
    /// generated one against).
    #[arg(long, num_args = 1..)]
    compare: Vec<PathBuf>,
    /// Panel labels, in order (default with --compare: the file names).
    #[arg(long, num_args = 1..)]
    label: Vec<String>,
    /// Skeleton of a .npy clip: a BVH of the rig, or a dataset's / run's skeletons/<name> folder.
    #[arg(long)]
    skeleton: Option<PathBuf>,
    /// Playback frame rate (default: the BVH's; 30 for .npy with a skeleton folder).
    #[arg(long, value_parser = fps_value)]
    fps: Option<f64>,
    /// Panel width in pixels.
    #[arg(long, default_value_t = 360, value_parser = pixels)]
    width: u16,
    /// Panel height in pixels.
    #[arg(long, default_value_t = 270, value_parser = pixels)]
    height: u16,
    /// Camera azimuth and elevation in degrees.
    #[arg(long, default_value_t = 35.0, value_parser = degrees)]
    azimuth: f64,
    #[arg(long, default_value_t = 20.0, value_parser = elevation)]
    elevation: f64,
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
    #[arg(long, value_enum, default_value_t = EvalModeArg::Loc)]
    mode: EvalModeArg,
    /// Seed of the official draws (NumPy legacy + CPython random, as `fixseed`).
    #[arg(long, default_value_t = 10)]
    seed: u64,
    /// Coverage repetitions (random subsets of the generated clips).
    #[arg(long, default_value_t = 10, value_parser = count::<1, 100_000>)]
    repetitions: usize,
    /// Use recorded draws (the reference's rng_draws.json format) instead of --seed.
    #[arg(long)]
    rng_draws: Option<PathBuf>,
    /// Quality figures: coverage threshold as a fraction of the rig's rest-pose height (docs/eval.md).
    #[arg(long, default_value_t = anytop::eval::quality::DEFAULT_THRESHOLD_REL, value_parser = threshold_rel)]
    threshold_rel: f64,
    /// Also print, per real clip, the share of its windows the generated clips, the held pose and the tiled
    /// real clips cover, and their median distance to it (% of the rig height): which actions are reached.
    #[arg(long)]
    per_clip: bool,
    /// Also write the metrics as JSON ({skeleton|FINAL: {metric: {mean, std}}, quality: {...}}; docs/formats.md).
    #[arg(long)]
    json: Option<PathBuf>,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum LossCropsArg {
    Reference,
    Run,
}

#[derive(clap::Args)]
struct LossArgs {
    /// Processed dataset: its skeletons' conditions and clips (the run's own, or one with held-out rigs).
    #[arg(long)]
    data: PathBuf,
    /// Batches of 8 crops per skeleton (timesteps spread evenly over the schedule; the same draws for every
    /// checkpoint at the same --seed).
    #[arg(long, default_value_t = 8, value_parser = count::<1, 10_000>)]
    batches: usize,
    /// Also write the figures as JSON (docs/formats.md).
    #[arg(long)]
    json: Option<PathBuf>,
    /// Which crops: `reference` (clips uniform, crops at their clip positions, no wrapping or chaining,
    /// whatever the run trained with: any two checkpoints scored alike) or `run` (the run's own crop
    /// sampling: e.g. the blind figure of a --chain-clips run on what it trains on).
    #[arg(long, value_enum, default_value = "reference")]
    crops: LossCropsArg,
    #[command(flatten)]
    run: InferenceArgs,
    /// Hide the progress bar.
    #[arg(long)]
    quiet: bool,
}

#[derive(clap::Args)]
struct MergeArgs {
    /// Processed datasets, in order: a later skeleton whose name is taken becomes `<folder>-<name>`.
    #[arg(required = true)]
    inputs: Vec<PathBuf>,
    /// Output dataset directory (replaced atomically if it already holds a dataset).
    #[arg(long, short)]
    out: PathBuf,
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
    #[arg(long, default_value_t = 2, value_parser = count::<1, 10_000>)]
    variants: usize,
    /// Random seed.
    #[arg(long, default_value_t = 10)]
    seed: u64,
    /// Which augmentations.
    #[arg(long, value_enum, default_value_t = KindArg::Both)]
    kind: KindArg,
}

/// `train --preset`.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
enum PresetArg {
    /// The official sizes (latent 128, 4 layers, FFN 1024, batch 16).
    Paper,
    /// Latent 64, 2 layers, FFN 256, batch 8: trainable on a CPU.
    CpuSmall,
    /// Latent 64, 4 layers, FFN 512, batch 8: ~0.4x cpu-small's speed, more capacity for many rigs.
    CpuMedium,
    /// For demos and tests (seconds).
    Tiny,
}

impl PresetArg {
    fn name(self) -> &'static str {
        match self {
            PresetArg::Paper => "paper",
            PresetArg::CpuSmall => "cpu-small",
            PresetArg::CpuMedium => "cpu-medium",
            PresetArg::Tiny => "tiny",
        }
    }
}

/// `augment --kind`.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
enum KindArg {
    Remove,
    Add,
    Both,
}

/// `eval --mode`.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
enum EvalModeArg {
    Loc,
    Rot,
}

/// `inpaint --mode`.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
enum InpaintModeArg {
    #[value(alias = "in-between")]
    Inbetween,
    #[value(alias = "body_part")]
    BodyPart,
}

/// `dift --correspond`.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
enum CorrespondArg {
    Joints,
    Frames,
}

/// A whole-number flag in `MIN..=MAX` (clap names the flag in the error).
fn count<const MIN: u64, const MAX: u64>(s: &str) -> std::result::Result<usize, String> {
    count64::<MIN, MAX>(s).and_then(|v| usize::try_from(v).map_err(|_| format!("{v} is too large")))
}

fn count64<const MIN: u64, const MAX: u64>(s: &str) -> std::result::Result<u64, String> {
    let v: u64 = s.trim().parse().map_err(|_| format!("'{}' is not a whole number", anytop::error::excerpt(s, 40)))?;
    if v < MIN {
        return Err(format!("must be at least {MIN}"));
    }
    if v > MAX {
        return Err(format!("{v} is absurdly large (at most {MAX})"));
    }
    Ok(v)
}

/// A finite real-valued flag in `[min, max]` (`(min, max]` with `open`).
fn real(s: &str, min: f64, open: bool, max: f64) -> std::result::Result<f64, String> {
    let v: f64 = s.trim().parse().map_err(|_| format!("'{}' is not a number", anytop::error::excerpt(s, 40)))?;
    let low = if open { v > min } else { v >= min };
    if !v.is_finite() || !low || v > max {
        return Err(format!("must be a finite number in {}{min}, {max}]", if open { "(" } else { "[" }));
    }
    Ok(v)
}

fn fps_value(s: &str) -> std::result::Result<f64, String> {
    real(s, 0.0, true, 10_000.0)
}

fn scale_value(s: &str) -> std::result::Result<f64, String> {
    real(s, 0.0, true, 1e9)
}

fn fraction(s: &str) -> std::result::Result<f64, String> {
    real(s, 0.0, false, 1.0)
}

fn threshold_rel(s: &str) -> std::result::Result<f64, String> {
    real(s, 0.0, true, 10.0)
}

fn degrees(s: &str) -> std::result::Result<f64, String> {
    real(s, -360.0, false, 360.0)
}

fn elevation(s: &str) -> std::result::Result<f64, String> {
    real(s, -90.0, false, 90.0)
}

fn pixels(s: &str) -> std::result::Result<u16, String> {
    count64::<16, 8192>(s).map(|v| v as u16)
}

/// The error and its causes up to the library's error, whose message already says what its source said.
fn report(e: &anyhow::Error) -> String {
    let mut parts: Vec<String> = Vec::new();
    for c in e.chain() {
        parts.push(c.to_string());
        if c.downcast_ref::<anytop::Error>().is_some() {
            break;
        }
    }
    parts.join(": ")
}

fn main() {
    // keep freed memory instead of returning it to the OS: big tensors are reallocated every step,
    // and fresh pages cost more than the arithmetic (rust-stack.md)
    unsafe {
        libmimalloc_sys::mi_option_set(15 /* mi_option_purge_delay */, -1)
    };
    // debugging knobs of the fast path's kernels: check the AVX2 / baseline variants on a wider CPU
    use anytop::model::fast::kernels::{limit_kernels, KernelLevel};
    if std::env::var_os("ANYTOP_NO_AVX2").is_some() {
        limit_kernels(KernelLevel::Baseline);
    } else if std::env::var_os("ANYTOP_NO_AVX512").is_some() {
        limit_kernels(KernelLevel::Avx2);
    }
    let cli = Cli::parse();
    let res = match cli.command {
        Command::Preprocess(a) => preprocess(a),
        Command::Augment(a) => augment(a),
        Command::Merge(a) => merge(a),
        Command::Synth { out, unseen } => synth(out, unseen),
        Command::Train(a) => train(a),
        Command::Sample(a) => sample(a),
        Command::Eval(a) => eval(a),
        Command::Loss(a) => loss(a),
        Command::Dift(a) => dift(a),
        Command::Render(a) => render(a),
        Command::Import(a) => import(a),
        Command::Segment(a) => segment(a),
        Command::Inpaint(a) => inpaint(a),
    };
    if let Err(e) = res {
        eprintln!("error: {}", report(&e));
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
    opts.progress = bars::progress(a.quiet);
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
    let kinds = match a.kind {
        KindArg::Both => vec![anytop::augment::Kind::Remove, anytop::augment::Kind::Add],
        KindArg::Remove => vec![anytop::augment::Kind::Remove],
        KindArg::Add => vec![anytop::augment::Kind::Add],
    };
    let s = anytop::augment::augment_dataset(&a.data, &a.out, a.variants, &kinds, a.seed).context("augment failed")?;
    for line in &s {
        println!("{line}");
    }
    println!("augmented dataset written to {}", a.out.display());
    Ok(())
}

fn merge(a: MergeArgs) -> Result<()> {
    let s = anytop::dataset::merge::merge(&a.inputs, &a.out).context("merge failed")?;
    for (input, old, new) in &s.renamed {
        println!("{}: skeleton '{old}' renamed '{new}' (the name was taken)", input.display());
    }
    println!("{} skeletons, {} clips: merged dataset written to {}", s.skeletons, s.clips, s.out.display());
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

/// The trained model and where it runs (sample, dift, segment, inpaint).
#[derive(clap::Args, Clone)]
struct InferenceArgs {
    /// Run directory written by `anytop train` (default: $ANYTOP_MODEL, else ./models/default, else the
    /// shipped models/default).
    #[arg(long, env = "ANYTOP_MODEL")]
    model: Option<PathBuf>,
    /// Seed of the random draws (the diffusion noise; for segment also the k-means restarts).
    #[arg(long, default_value_t = 10)]
    seed: u64,
    #[command(flatten)]
    compute: ComputeArgs,
}

/// Where and how the denoiser runs (train, sample, dift, segment, inpaint).
#[derive(clap::Args, Clone, Copy)]
struct ComputeArgs {
    /// Run on the first CUDA GPU (needs a build with `--features cuda`; uses the candle engine).
    #[arg(long)]
    cuda: bool,
    /// Denoiser implementation on the CPU: `fast` (explicit forward and backward, the default) or `candle`
    /// (autograd; the reference implementation).
    #[arg(long, value_enum, default_value_t = EngineArg::Fast)]
    engine: EngineArg,
    /// Sample with the run's raw weights (`model.safetensors`) instead of their moving average
    /// (`ema.safetensors`, the default when the run has one). No effect on `train`.
    #[arg(long)]
    raw_weights: bool,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
enum FramePositionsArg {
    Random,
    Crop,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
enum LossWeightingArg {
    Uniform,
    V,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
enum ClipSamplingArg {
    Uniform,
    Frames,
    SqrtFrames,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
enum RootStdArg {
    Pooled,
    Own,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
enum EngineArg {
    Fast,
    Candle,
}

impl ComputeArgs {
    fn device(&self) -> Result<anytop::candle_core::Device> {
        if self.cuda {
            anytop::candle_core::Device::new_cuda(0).context("no CUDA device (build with `--features cuda` on a machine with a GPU)")
        } else {
            Ok(anytop::candle_core::Device::Cpu)
        }
    }
    fn engine(&self) -> anytop::model::Engine {
        match self.engine {
            EngineArg::Fast => anytop::model::Engine::Fast,
            EngineArg::Candle => anytop::model::Engine::Candle,
        }
    }
    fn inference(&self) -> anytop::model::Inference {
        let weights = if self.raw_weights { anytop::model::WeightSet::Raw } else { anytop::model::WeightSet::Ema };
        anytop::model::Inference { engine: self.engine(), weights }
    }
}

fn train(a: TrainArgs) -> Result<()> {
    let opts = anytop::train::TrainOptions {
        data: a.data,
        out: a.out.clone(),
        preset: a.preset.name().into(),
        steps: a.steps,
        batch_size: a.batch_size,
        seed: a.seed,
        save_every: a.save_every,
        lr: a.lr,
        frame_positions: a.frame_positions.map(|p| match p {
            FramePositionsArg::Random => anytop::train::FramePositions::Random,
            FramePositionsArg::Crop => anytop::train::FramePositions::Crop,
        }),
        temporal_relative_bias: a.temporal_relative_bias,
        self_condition: a.self_condition,
        x0_skip: a.x0_skip,
        loss_weighting: a.loss_weighting.map(|w| match w {
            LossWeightingArg::Uniform => anytop::train::LossWeighting::Uniform,
            LossWeightingArg::V => anytop::train::LossWeighting::V,
        }),
        loop_crops: a.loop_crops,
        chain_clips: a.chain_clips,
        dropout: a.dropout,
        clip_sampling: a.clip_sampling.map(|c| match c {
            ClipSamplingArg::Uniform => anytop::train::ClipSampling::Uniform,
            ClipSamplingArg::Frames => anytop::train::ClipSampling::Frames,
            ClipSamplingArg::SqrtFrames => anytop::train::ClipSampling::SqrtFrames,
        }),
        augment: if a.no_augment { Some(false) } else { a.augment.then_some(true) },
        root_std: a.root_std.map(|r| match r {
            RootStdArg::Pooled => anytop::train::RootStd::Pooled,
            RootStdArg::Own => anytop::train::RootStd::Own,
        }),
        diffusion_steps: a.diffusion_steps,
        text_encoder: anytop::text::TextEncoder::parse(&a.text_encoder)?,
        resume: a.resume,
        progress: bars::progress(a.quiet),
        device: a.compute.device()?,
        engine: a.compute.engine(),
        hold_out: a.hold_out,
        stop: anytop::progress::StopFlag::new(),
    };
    // Ctrl-C asks the run to save a checkpoint and stop
    let stop = opts.stop.clone();
    let _ = ctrlc::set_handler(move || stop.request());
    let r = anytop::train::train(&opts).context("train failed")?;
    if r.steps_trained == 0 && !r.interrupted {
        // nothing left to train (a resume at or past --steps): the record is up to date
        println!("run already at step {} (no steps trained; raise --steps to continue); run in {}", r.step, a.out.display());
        return Ok(());
    }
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

#[derive(Clone, Copy, clap::ValueEnum)]
enum SamplerArg {
    Ddpm,
    Ddim,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum SpacingArg {
    LogSnr,
    Uniform,
}

impl From<SpacingArg> for anytop::diffusion::Spacing {
    fn from(s: SpacingArg) -> Self {
        match s {
            SpacingArg::LogSnr => anytop::diffusion::Spacing::LogSnr,
            SpacingArg::Uniform => anytop::diffusion::Spacing::Uniform,
        }
    }
}

/// `sample`'s sampler and denoising steps: `--steps`, else the sampler's default (25 for DDIM, the full
/// schedule for DDPM).
fn sampling(a: &SampleArgs) -> Result<(anytop::diffusion::Sampler, Option<usize>)> {
    let s = a.denoise.sampler(SamplerArg::Ddim)?;
    Ok((s, a.denoise.steps.or(s.default_steps())))
}

/// `inpaint`'s sampler and denoising steps: DDPM unless asked otherwise, `--steps` else the full schedule
/// (the seams of in-betweening are smoother so, `docs/deviations.md`).
fn inpaint_sampling(a: &InpaintArgs) -> Result<(anytop::diffusion::Sampler, Option<usize>)> {
    Ok((a.denoise.sampler(SamplerArg::Ddpm)?, a.denoise.steps))
}

fn sample(a: SampleArgs) -> Result<()> {
    let (sampler, steps) = sampling(&a)?;
    let opts = anytop::sample::SampleOptions {
        model: anytop::inference::model_dir(a.run.model)?,
        skeleton: a.skeleton,
        frames: a.frames,
        num: a.num,
        seed: a.run.seed,
        steps,
        sampler,
        spacing: a.denoise.spacing.into(),
        out: a.out.clone(),
        stats_from: a.stats_from,
        face_joints: a.face_joints.map(|v| [v[0].clone(), v[1].clone(), v[2].clone(), v[3].clone()]),
        preview: a.preview,
        original_units: a.original_units,
        progress: bars::progress(a.quiet),
        device: a.run.compute.device()?,
        inference: a.run.compute.inference(),
        clean_feet: a.clean_feet || !a.no_clean_feet,
        keep_root_path: a.keep_root_path,
        guide: a.denoise.guide(),
    };
    let r = anytop::sample::sample(&opts).context("sample failed")?;
    for w in &r.warnings {
        eprintln!("warning: {w}");
    }
    println!("statistics: {}", r.stats_source);
    for n in &r.notes {
        println!("{n}");
    }
    for f in &r.files {
        println!("{}", f.display());
    }
    Ok(())
}

fn eval(a: EvalArgs) -> Result<()> {
    use anytop::eval::metrics::Mode;
    let mode = match a.mode {
        EvalModeArg::Loc => Mode::Loc,
        EvalModeArg::Rot => Mode::Rot,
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
    let quality = anytop::eval::quality::QualityOptions { threshold_rel: a.threshold_rel };
    let r = anytop::eval::evaluate_with(&opts, &quality).context("eval failed")?;
    for w in &r.warnings {
        eprintln!("warning: {w}");
    }
    print!("{}", anytop::eval::format_table(&r));
    println!();
    print!("{}", anytop::eval::format_quality_table(&r));
    if a.per_clip {
        println!();
        print!("{}", anytop::eval::format_per_clip_table(&r));
    }
    println!("({} skeletons, {:.2} s)", r.order.len(), t.elapsed().as_secs_f64());
    if let Some(j) = a.json {
        let text = serde_json::to_string_pretty(&anytop::eval::to_json(&r))?;
        anytop::io::write_atomic(&j, text.as_bytes())?;
        println!("metrics written to {}", j.display());
    }
    Ok(())
}

fn loss(a: LossArgs) -> Result<()> {
    let model = anytop::inference::model_dir(a.run.model)?;
    let device = a.run.compute.device()?;
    let ck = anytop::inference::Checkpoint::load_with(&model, &device, a.run.compute.inference()).context("loss failed")?;
    let crops = match a.crops {
        LossCropsArg::Reference => anytop::train::LossCrops::Reference,
        LossCropsArg::Run => anytop::train::LossCrops::Run,
    };
    let rows = anytop::train::skeleton_losses_with(&ck, &a.data, a.batches, a.run.seed, crops, &device, &bars::progress(a.quiet)).context("loss failed")?;
    print!("{}", anytop::train::format_skeleton_losses(&rows));
    if let Some(j) = a.json {
        let doc = serde_json::json!({
            "model": model, "weights": ck.weights, "data": a.data, "batches": a.batches, "seed": a.run.seed, "crops": crops, "skeletons": rows,
        });
        anytop::io::write_atomic(&j, serde_json::to_string_pretty(&doc)?.as_bytes())?;
        println!("figures written to {}", j.display());
    }
    Ok(())
}

fn dift(a: DiftArgs) -> Result<()> {
    use anytop::dift::{Correspond, DiftOptions};
    let correspond = a.correspond.map(|c| match c {
        CorrespondArg::Joints => Correspond::Joints,
        CorrespondArg::Frames => Correspond::Frames,
    });
    let base = if correspond == Some(Correspond::Frames) { DiftOptions::frames() } else { DiftOptions::joints() };
    let opts = DiftOptions { t: a.t.unwrap_or(base.t), layer: a.layer.unwrap_or(base.layer), seed: a.run.seed };
    let req = anytop::dift::DiftRequest {
        model: anytop::inference::model_dir(a.run.model)?,
        target: (a.tgt, a.skel.spec(None)),
        reference: (!a.reference.is_empty()).then(|| (a.reference, a.skel.spec(Some(a.ref_skeleton.unwrap_or_default())))),
        correspond,
        opts,
        out: a.out,
        preview: a.preview,
        device: a.run.compute.device()?,
        inference: a.run.compute.inference(),
    };
    let r = anytop::dift::run(&req).context("dift failed")?;
    for w in &r.warnings {
        eprintln!("warning: {w}");
    }
    if let Some(rn) = &r.reference_name {
        println!("{} -> {} (t={}, layer={})", r.target_name, rn, opts.t, opts.layer);
        for m in &r.matches {
            match (&m.target_name, &m.reference_name) {
                (Some(t), Some(rf)) => println!("{:>4} {:<28} -> {:>4} {:<28} {:.3}", m.target, t, m.reference, rf, m.cosine),
                _ => println!("frame {:>5} -> {:>5}  {:.3}", m.target, m.reference, m.cosine),
            }
        }
    }
    for f in &r.files {
        println!("{}", f.display());
    }
    Ok(())
}

fn segment(a: SegmentArgs) -> Result<()> {
    let req = anytop::segment::SegmentRequest {
        model: anytop::inference::model_dir(a.run.model)?,
        inputs: a.input,
        skeleton: a.skel.spec(None),
        dift: anytop::dift::DiftOptions { t: a.t, layer: a.layer, seed: a.run.seed },
        opts: anytop::segment::SegmentOptions { k: a.k, pca_dims: a.pca, restarts: a.restarts, seed: a.run.seed },
        out: a.out,
        device: a.run.compute.device()?,
        inference: a.run.compute.inference(),
    };
    let r = anytop::segment::run(&req).context("segment failed")?;
    for w in &r.warnings {
        eprintln!("warning: {w}");
    }
    println!("{} segments (PCA keeps {:.1} % of the variance):", r.segmentation.segments.len(), 100.0 * r.segmentation.explained_variance);
    for s in &r.segmentation.segments {
        println!("  frames {:>5}..{:<5} label {}", s.start, s.end, s.label);
    }
    for f in &r.files {
        println!("{}", f.display());
    }
    Ok(())
}

fn inpaint(a: InpaintArgs) -> Result<()> {
    let (sampler, steps) = inpaint_sampling(&a)?;
    let mode = match a.mode {
        InpaintModeArg::Inbetween => {
            anytop::inpaint::Mode::Inbetween { keep_prefix: a.keep_prefix, keep_suffix: a.keep_suffix, ease_frames: a.ease_frames, anchor_end: !a.free_end }
        }
        InpaintModeArg::BodyPart => anytop::inpaint::Mode::BodyPart { joints: a.joints },
    };
    let req = anytop::inpaint::InpaintRequest {
        model: anytop::inference::model_dir(a.run.model)?,
        inputs: a.input,
        skeleton: a.skel.spec(None),
        mode,
        num: a.num,
        seed: a.run.seed,
        steps,
        sampler,
        spacing: a.denoise.spacing.into(),
        out: a.out,
        progress: bars::progress(a.quiet),
        device: a.run.compute.device()?,
        inference: a.run.compute.inference(),
        guide: a.denoise.guide(),
    };
    let r = anytop::inpaint::run(&req).context("inpaint failed")?;
    for w in &r.warnings {
        eprintln!("warning: {w}");
    }
    for f in &r.files {
        println!("{}", f.display());
    }
    Ok(())
}

fn render(a: RenderArgs) -> Result<()> {
    let opts = anytop::render::RenderOptions { width: a.width, height: a.height, azimuth: a.azimuth, elevation: a.elevation, ..Default::default() };
    let inputs: Vec<PathBuf> = std::iter::once(a.input).chain(a.compare).collect();
    let warnings = anytop::render::render_files(&inputs, a.skeleton.as_deref(), a.fps, &a.label, &opts, &a.out).context("render failed")?;
    for w in &warnings {
        eprintln!("warning: {w}");
    }
    println!("{}", a.out.display());
    Ok(())
}

fn import(a: ImportArgs) -> Result<()> {
    let opts = anytop::import::ImportOptions { fps: a.fps, scale: a.scale, keep_helpers: a.keep_helpers, name: None };
    let (files, notes) = anytop::import::import_files(&a.input, &a.out, &opts).context("import failed")?;
    for n in &notes {
        eprintln!("note: {n}");
    }
    for f in &files {
        println!("{}", f.display());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use anytop::diffusion::Sampler;

    fn sample_args(extra: &[&str]) -> Result<SampleArgs> {
        let argv = ["anytop", "sample", "--skeleton", "horse", "--out", "x"].iter().chain(extra).copied();
        match Cli::try_parse_from(argv)?.command {
            Command::Sample(a) => Ok(a),
            _ => bail!("not sample"),
        }
    }

    fn parsed(extra: &[&str]) -> Result<(Sampler, Option<usize>)> {
        sampling(&sample_args(extra)?)
    }

    #[test]
    fn sample_defaults_to_25_ddim_steps_and_ddpm_to_the_full_schedule() {
        assert_eq!(parsed(&[]).unwrap(), (Sampler::Ddim { eta: 0.0 }, Some(25)));
        assert_eq!(parsed(&["--eta", "0.5", "--steps", "50"]).unwrap(), (Sampler::Ddim { eta: 0.5 }, Some(50)));
        assert_eq!(parsed(&["--sampler", "ddpm"]).unwrap(), (Sampler::Ddpm, None));
        assert_eq!(parsed(&["--sampler", "ddpm", "--steps", "10"]).unwrap(), (Sampler::Ddpm, Some(10)));
        let err = parsed(&["--sampler", "ddpm", "--eta", "0.5"]).unwrap_err().to_string();
        assert!(err.contains("--eta") && err.contains("ddim"), "{err}");
    }

    #[test]
    fn inpaint_defaults_to_ddpm_over_the_full_schedule() {
        let inpaint = |extra: &[&str]| -> Result<(Sampler, Option<usize>)> {
            let argv = ["anytop", "inpaint", "--input", "a.npy", "--mode", "in-between", "--out", "x"].iter().chain(extra).copied();
            match Cli::try_parse_from(argv)?.command {
                Command::Inpaint(a) => inpaint_sampling(&a),
                _ => bail!("not inpaint"),
            }
        };
        assert_eq!(inpaint(&[]).unwrap(), (Sampler::Ddpm, None));
        assert_eq!(inpaint(&["--sampler", "ddim", "--eta", "1", "--steps", "30"]).unwrap(), (Sampler::Ddim { eta: 1.0 }, Some(30)));
        assert!(inpaint(&["--eta", "0.5"]).is_err(), "--eta without ddim");
    }
}
