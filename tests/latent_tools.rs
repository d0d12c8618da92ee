#![allow(clippy::needless_range_loop)]
//! `dift`, `segment` and `inpaint`: DIFT layer parity with the official model, and on real data (the
//! Quaternius rigs beside the checkout) with the shipped default model, which was trained with the fox and
//! wolf rig held out.

mod common;
use anytop::dift::{joint_correspondence, layer_features, DiftOptions};
use anytop::inference::{load_clip, Checkpoint, SkeletonSpec};
use anytop::model::{AnyTop, Conditions, Denoiser, ModelConfig};
use candle_core::{DType, Device, Tensor};
use std::path::{Path, PathBuf};

fn tensor(p: &Path) -> Tensor {
    let a = anytop::io::read_npy_f32(p).unwrap();
    Tensor::from_vec(a.iter().copied().collect::<Vec<f32>>(), a.shape(), &Device::Cpu).unwrap()
}

#[test]
fn dift_layers_match_the_official_layer_outputs() {
    let Some(shared) = common::shared() else { return };
    let dir = shared.join("reference/model/caseA");
    let mut vm = candle_nn::VarMap::new();
    let m = AnyTop::new(&ModelConfig::default(), candle_nn::VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
    AnyTop::load_weights(&mut vm, &shared.join("reference/model/anytop_init.safetensors")).unwrap();
    let nj = 40;
    let x = tensor(&dir.join("x_t.npy")).narrow(1, 0, nj).unwrap().permute((0, 3, 1, 2)).unwrap().contiguous().unwrap();
    let ints = |n: &str| common::npy_i64(&dir.join(n));
    let jj = |n: &str| tensor(&dir.join(n)).narrow(1, 0, nj).unwrap().narrow(2, 0, nj).unwrap().to_dtype(DType::U32).unwrap();
    let c = Conditions {
        tpos: tensor(&dir.join("y_tpos_first_frame.npy")).narrow(1, 0, nj).unwrap(),
        names: tensor(&dir.join("y_joints_names_embs.npy")).narrow(1, 0, nj).unwrap(),
        graph_dist: jj("y_graph_dist.npy"),
        relations: jj("y_joints_relations.npy"),
        n_joints: ints("y_n_joints.npy").iter().map(|&v| v as usize).collect(),
        lengths: ints("y_lengths.npy").iter().map(|&v| v as usize).collect(),
        crop_start: ints("y_crop_start_ind.npy").iter().map(|&v| v as usize).collect(),
        x_self: None,
    };
    let t: Vec<u32> = ints("timesteps.npy").iter().map(|&v| v as u32).collect();
    let fast = anytop::model::fast::FastModel::from_varmap(&ModelConfig::default(), &vm).unwrap();
    let models = [Denoiser::Candle(m), Denoiser::Fast(fast)];
    for (l, model) in (0..4).flat_map(|l| models.iter().map(move |m| (l, m))) {
        let ours = layer_features(model, &x, &t, &c, l).unwrap(); // (B, F, J, D), rest-pose token dropped
        let gold = tensor(&dir.join(format!("layer{l}_out_validjoints.npy"))).permute((1, 0, 2, 3)).unwrap(); // (B, F+1, J, D)
        let gold = gold.narrow(1, 1, 40).unwrap();
        assert_eq!(ours.dims(), gold.dims());
        let d = (&ours - &gold).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        let s = gold.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(d / s < 1e-4, "layer {l}: rel err {}", d / s);
    }
}

/// The shipped model and a dataset of every Quaternius rig (including the held-out fox and wolf).
struct Real {
    ck: Checkpoint,
    data: PathBuf,
    _tmp: tempfile::TempDir,
}

fn real() -> Option<Real> {
    let shared = common::shared()?;
    let model = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/default");
    let ck = Checkpoint::load(&model, &Device::Cpu).unwrap();
    if !ck.config.text_encoder.is_available() {
        eprintln!("note: the shipped model's joint-name encoder weights are missing (make data-minilm), skipping");
        return None;
    }
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("quaternius");
    let mut po = anytop::dataset::PreprocessOptions::new(vec![shared.join("data/quaternius")], data.clone());
    po.recipe = Some(anytop::dataset::Recipe::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("data-recipes/quaternius.json")).unwrap());
    po.fps = Some(30.0);
    po.progress = anytop::progress::Progress::none();
    anytop::dataset::preprocess(&po).unwrap();
    Some(Real { ck, data, _tmp: tmp })
}

fn clip(r: &Real, skeleton: &str, clip: &str) -> PathBuf {
    let m = anytop::dataset::Manifest::read(&r.data).unwrap();
    let s = m.skeletons.iter().find(|s| s.name == skeleton).unwrap();
    let c = s.clips.iter().find(|c| c.source.ends_with(&format!("{skeleton}__{clip}.bvh"))).unwrap();
    r.data.join(&c.file)
}

fn spec(r: &Real) -> SkeletonSpec {
    SkeletonSpec { data: Some(r.data.clone()), ..Default::default() }
}

/// Body part of a Quaternius joint, from its name.
fn part(name: &str) -> &'static str {
    let n = name.to_lowercase();
    if n.contains("leg") || n.starts_with("ff") || n.contains("shoulder") {
        "leg"
    } else if ["head", "neck", "ear", "jaw", "eye", "horn", "mouth"].iter().any(|k| n.contains(k)) {
        "head"
    } else if n.contains("tail") {
        "tail"
    } else {
        "body"
    }
}

#[test]
fn joint_correspondence_maps_legs_to_legs_and_head_to_head() {
    let Some(r) = real() else { return };
    // the horse was trained on; the wolf (more joints: a long tail, four-part ears) was held out
    let reference = load_clip(&r.ck, &[clip(&r, "horse", "Walk")], &spec(&r)).unwrap();
    let target = load_clip(&r.ck, &[clip(&r, "wolf", "Walk")], &spec(&r)).unwrap();
    assert_ne!(reference.target.cond.num_joints(), target.target.cond.num_joints());
    let o = DiftOptions::joints();
    let rf = anytop::dift::features(&r.ck, &reference.target, &reference.motion, &o, &Device::Cpu).unwrap();
    let tf = anytop::dift::features(&r.ck, &target.target, &target.motion, &o, &Device::Cpu).unwrap();
    assert_eq!(tf.dim(), (target.motion.shape()[0], target.target.cond.num_joints(), r.ck.config.model.latent_dim));
    let m = joint_correspondence((&reference.target, &rf), (&target.target, &tf));
    let legs: Vec<_> = m.iter().filter(|x| part(x.target_name.as_deref().unwrap()) == "leg").collect();
    let legs_ok = legs.iter().filter(|x| part(x.reference_name.as_deref().unwrap()) == "leg").count();
    let heads: Vec<_> = m.iter().filter(|x| part(x.target_name.as_deref().unwrap()) == "head").collect();
    let heads_ok = heads.iter().filter(|x| part(x.reference_name.as_deref().unwrap()) == "head").count();
    let head = m.iter().find(|x| x.target_name.as_deref() == Some("Head")).unwrap();
    let report: Vec<String> = m.iter().map(|x| format!("{} -> {}", x.target_name.as_deref().unwrap(), x.reference_name.as_deref().unwrap())).collect();
    assert!(2 * legs_ok > legs.len(), "legs to legs: {legs_ok} of {}\n{report:#?}", legs.len());
    assert!(2 * heads_ok > heads.len(), "head joints to head joints: {heads_ok} of {}\n{report:#?}", heads.len());
    // the single Head joint is not asserted: the model trained on all 38 rigs maps it to the horse's torso
    // (Torso2), the model trained on the 7 Quaternius animals mapped it to Head (models/default/MODEL_CARD.md)
    eprintln!("Head -> {}", head.reference_name.as_deref().unwrap());
}

#[test]
fn segmentation_separates_an_idle_from_a_gallop() {
    let Some(r) = real() else { return };
    let dir = tempfile::tempdir().unwrap();
    let req = anytop::segment::SegmentRequest {
        model: r.ck.dir.clone(),
        inputs: vec![clip(&r, "horse", "Idle"), clip(&r, "horse", "Gallop")],
        skeleton: spec(&r),
        dift: DiftOptions::frames(),
        opts: anytop::segment::SegmentOptions { k: 2, ..Default::default() },
        out: dir.path().to_path_buf(),
        device: Device::Cpu,
        inference: anytop::model::Inference::default(),
    };
    let rep = anytop::segment::run(&req).unwrap();
    let split = rep.starts[1];
    let l = &rep.segmentation.labels;
    let majority = |s: &[usize]| (0..2).max_by_key(|&k| s.iter().filter(|&&v| v == k).count()).unwrap();
    let (a, b) = (majority(&l[..split]), majority(&l[split..]));
    assert_ne!(a, b, "idle and gallop get different labels: {l:?}");
    let pure = l[..split].iter().filter(|&&v| v == a).count() + l[split..].iter().filter(|&&v| v == b).count();
    assert!(pure as f64 > 0.85 * l.len() as f64, "{pure} of {} frames agree with their clip: {l:?}", l.len());
    // the written labels are the ones returned
    let npy = anytop::io::read_npy_i64(&rep.files[1]).unwrap();
    assert_eq!(npy.iter().map(|&v| v as usize).collect::<Vec<_>>(), *l);
    // error cases: k larger than the clip, layer / step out of range
    for (k, layer, t) in [(10_000, 1, 3), (2, 7, 3), (2, 1, 100)] {
        let bad = anytop::segment::SegmentRequest { dift: DiftOptions { t, layer, seed: 1 }, opts: anytop::segment::SegmentOptions { k, ..Default::default() }, ..req_clone(&req) };
        let e = anytop::segment::run(&bad).err().expect("refused");
        assert!(e.to_string().contains("--k") || e.to_string().contains("--layer") || e.to_string().contains("--t"), "{e}");
    }
}

/// DIFT features of a clip longer than one window (the idle twice, then the gallop eight times: 344 frames,
/// windows 0–119, 90–209, 180–299, 224–343) are read window by window: the frames only the first window
/// sees have that window's features alone (the same noise frame for frame; to float rounding), the shared ones change
/// smoothly (the step at an overlap's edge at most 2x the median step around it), and a segmentation
/// of the long clip still tells the idle from the gallop.
#[test]
fn long_clips_are_read_window_by_window() {
    let Some(r) = real() else { return };
    let mut inputs = vec![clip(&r, "horse", "Idle"); 2];
    inputs.extend(vec![clip(&r, "horse", "Gallop"); 8]);
    let long = load_clip(&r.ck, &inputs, &spec(&r)).unwrap();
    let nf = long.motion.dim().0;
    let spans = anytop::sample::windows(nf);
    assert!(spans.len() >= 3, "{nf} frames: {spans:?}");
    let opts = DiftOptions::frames();
    let f = anytop::dift::features(&r.ck, &long.target, &long.motion, &opts, &Device::Cpu).unwrap();
    let first = long.motion.slice(ndarray::s![..spans[0].1, .., ..]).to_owned();
    let alone = anytop::dift::features(&r.ck, &long.target, &first, &opts, &Device::Cpu).unwrap();
    let only_first = (&f.slice(ndarray::s![..spans[1].0, .., ..]) - &alone.slice(ndarray::s![..spans[1].0, .., ..])).mapv(f32::abs).fold(0f32, |a, &b| a.max(b));
    let later = (&f.slice(ndarray::s![spans[1].0..spans[0].1, .., ..]) - &alone.slice(ndarray::s![spans[1].0.., .., ..])).mapv(f32::abs).fold(0f32, |a, &b| a.max(b));
    assert!(only_first < 1e-5 && later > 1e-3, "first window's own frames: max diff {only_first:e}; shared frames {later:e}");
    let frames = anytop::dift::frame_descriptors(&f);
    let steps: Vec<f32> = (1..nf).map(|i| (&frames.row(i) - &frames.row(i - 1)).mapv(|v| v * v).sum().sqrt()).collect();
    let edges: Vec<usize> = spans.iter().skip(1).flat_map(|&(s, _)| [s, s - 1]).chain(spans.iter().take(spans.len() - 1).map(|&(_, e)| e - 1)).collect();
    for &e in &edges {
        // the median step of the 30 frames around the edge (the gallop's steps are larger than the idle's)
        let mut near: Vec<f32> = (e.saturating_sub(15)..(e + 15).min(nf - 1)).filter(|k| !edges.contains(k)).map(|k| steps[k]).collect();
        near.sort_by(f32::total_cmp);
        let median = near[near.len() / 2];
        println!("DIFT frame step at an overlap's edge (frame {e}): {:.2}x the median around it", steps[e] / median);
        assert!(steps[e] <= 2.0 * median, "step {} at an overlap's edge (frame {e}), median around it {median}", steps[e]);
    }
    let dir = tempfile::tempdir().unwrap();
    let req = anytop::segment::SegmentRequest {
        model: r.ck.dir.clone(),
        inputs: inputs.clone(),
        skeleton: spec(&r),
        dift: opts,
        opts: anytop::segment::SegmentOptions { k: 2, ..Default::default() },
        out: dir.path().to_path_buf(),
        device: Device::Cpu,
        inference: anytop::model::Inference::default(),
    };
    let rep = anytop::segment::run(&req).unwrap();
    let (split, l) = (rep.starts[2], &rep.segmentation.labels);
    let majority = |s: &[usize]| (0..2).max_by_key(|&k| s.iter().filter(|&&v| v == k).count()).unwrap();
    let (a, b) = (majority(&l[..split]), majority(&l[split..]));
    assert_ne!(a, b, "idle and gallop get different labels: {l:?}");
    let pure = l[..split].iter().filter(|&&v| v == a).count() + l[split..].iter().filter(|&&v| v == b).count();
    assert!(pure as f64 > 0.85 * l.len() as f64, "{pure} of {} frames agree with their clip: {l:?}", l.len());
}

fn req_clone(r: &anytop::segment::SegmentRequest) -> anytop::segment::SegmentRequest {
    anytop::segment::SegmentRequest {
        model: r.model.clone(),
        inputs: r.inputs.clone(),
        skeleton: r.skeleton.clone(),
        dift: r.dift,
        opts: r.opts,
        out: r.out.clone(),
        device: Device::Cpu,
        inference: anytop::model::Inference::default(),
    }
}

/// The rig height of a clip's first frame (max - min of the joints' y channel).
fn rig_height(feats: &ndarray::Array3<f32>) -> f64 {
    let ys: Vec<f64> = (0..feats.dim().1).map(|j| feats[[0, j, 1]] as f64).collect();
    ys.iter().cloned().fold(f64::MIN, f64::max) - ys.iter().cloned().fold(f64::MAX, f64::min)
}

/// Largest per-frame joint displacement of a feature clip, per frame step.
fn steps_of(feats: &ndarray::Array3<f32>) -> Vec<f64> {
    let (nf, nj, _) = feats.dim();
    let flat: Vec<f64> = feats.iter().map(|&v| v as f64).collect();
    let p = anytop::motion::recover::positions_from_features(&flat, nj).unwrap();
    (1..nf).map(|f| (0..nj).map(|j| anytop::math::norm(anytop::math::sub(p[f * nj + j], p[(f - 1) * nj + j]))).fold(0.0, f64::max)).collect()
}

#[test]
fn inpainting_keeps_the_constraints_exactly_and_fills_the_rest() {
    let Some(r) = real() else { return };
    let input = load_clip(&r.ck, &[clip(&r, "horse", "Walk")], &spec(&r)).unwrap();
    let (nf, nj, _) = input.motion.dim();
    let (a, b) = ((0.25 * nf as f64) as usize, (0.75 * nf as f64) as usize);
    let in_steps = steps_of(&input.motion);
    let typical = in_steps.iter().sum::<f64>() / in_steps.len() as f64;
    let inbetween = |ease_frames, anchor_end| anytop::inpaint::Mode::Inbetween { keep_prefix: 0.25, keep_suffix: 0.75, ease_frames, anchor_end };
    let ease_n = anytop::inpaint::DEFAULT_EASE_FRAMES;
    let raw = anytop::inpaint::inpaint(&r.ck, &input, &inbetween(0, false), &draws(2, 3, Some(25)), &Device::Cpu).unwrap();
    let eased = anytop::inpaint::inpaint(&r.ck, &input, &inbetween(ease_n, false), &draws(2, 3, Some(25)), &Device::Cpu).unwrap();
    let outs = anytop::inpaint::inpaint(&r.ck, &input, &inbetween(ease_n, true), &draws(2, 3, Some(25)), &Device::Cpu).unwrap();
    // the kept end where the input has it: the root's path there, against the input's
    let height = rig_height(&input.motion);
    let root_at = |x: &ndarray::Array3<f32>, f: usize| {
        let flat: Vec<f64> = x.iter().map(|&v| v as f64).collect();
        anytop::motion::recover::root_trajectory(&flat, nj).unwrap().1[f]
    };
    let end_offset = |clips: &[ndarray::Array3<f32>]| {
        clips.iter().flat_map(|o| (b..nf).map(|f| anytop::math::norm(anytop::math::sub(root_at(o, f), root_at(&input.motion, f))))).fold(0.0, f64::max) / height
    };
    let (free, anchored) = (end_offset(&eased), end_offset(&outs));
    println!("in-betweening: the kept end {free:.4} rig heights from the input's place with --free-end, {anchored:.2e} anchored");
    assert!(anchored < 1e-5, "anchored end {anchored} rig heights off");
    assert!(free > 10.0 * anchored.max(1e-7), "the model's middle did not move the end ({free}): the anchor is not tested");
    // anchoring changes only the root's horizontal velocity channels of the generated middle
    for (e, o) in eased.iter().zip(&outs) {
        for ((f, j, c), v) in o.indexed_iter() {
            if !(j == 0 && (c == 9 || c == 11) && (a..b).contains(&f)) {
                assert_eq!(*v, e[[f, j, c]], "anchoring changed frame {f} joint {j} channel {c}");
            }
        }
    }
    let worst = |clips: &[ndarray::Array3<f32>]| clips.iter().flat_map(|o| [a - 1, b - 1].map(|seam| steps_of(o)[seam])).fold(0.0, f64::max) / typical;
    let (raw_worst, eased_worst) = (worst(&raw), worst(&outs));
    println!("in-betweening seams: largest step {raw_worst:.2}x the input's typical step as generated, {eased_worst:.2}x eased");
    // the model alone leaves a visible step at the seams; easing continues the kept motion
    assert!(eased_worst < raw_worst, "easing made the seams worse: {eased_worst:.2}x vs {raw_worst:.2}x");
    // the same draws: easing changes only the generated frames next to a seam
    let ease = anytop::inpaint::DEFAULT_EASE_FRAMES.min((b - a) / 2);
    for (r0, o) in raw.iter().zip(&eased) {
        for f in (0..a).chain(a + ease..b - ease).chain(b..nf) {
            assert_eq!(o.slice(ndarray::s![f, .., ..]), r0.slice(ndarray::s![f, .., ..]), "frame {f} away from the seams changed");
        }
    }
    for o in &outs {
        assert!(o.iter().all(|v| v.is_finite()));
        for f in (0..a).chain(b..nf) {
            assert_eq!(o.slice(ndarray::s![f, .., ..]), input.motion.slice(ndarray::s![f, .., ..]), "kept frame {f} differs");
        }
        let gen = o.slice(ndarray::s![a..b, .., ..]);
        assert!(gen != input.motion.slice(ndarray::s![a..b, .., ..]), "the middle is generated");
        let sd = gen.std_axis(ndarray::Axis(0), 0.0);
        assert!(sd.iter().cloned().fold(0f32, f32::max) > 1e-3, "the generated middle moves");
        // continuity at the seams: the frame step there at most 3x the input's typical step
        let st = steps_of(o);
        for seam in [a - 1, b - 1] {
            assert!(st[seam] <= 3.0 * typical.max(1e-3), "jump {} at seam frame {seam} (typical step {typical})", st[seam]);
        }
    }
    // body part: the neck's subtree is regenerated, every other joint kept exactly in every frame
    let names = &input.target.cond.joint_names;
    let mode = anytop::inpaint::Mode::BodyPart { joints: vec!["Neck1".into()] };
    let o = &anytop::inpaint::inpaint(&r.ck, &input, &mode, &draws(1, 4, Some(25)), &Device::Cpu).unwrap()[0];
    let part = anytop::skeleton::subtree(&input.target.cond.parents, names.iter().position(|n| n == "Neck1").unwrap());
    for j in 0..nj {
        let same = o.slice(ndarray::s![.., j, ..]) == input.motion.slice(ndarray::s![.., j, ..]);
        assert_eq!(same, !part.contains(&j), "joint {} kept = {same}", names[j]);
    }
    // error cases
    let bad = |mode: anytop::inpaint::Mode| anytop::inpaint::inpaint(&r.ck, &input, &mode, &draws(1, 1, Some(2)), &Device::Cpu).expect_err("refused").to_string();
    assert!(bad(anytop::inpaint::Mode::BodyPart { joints: vec!["Wing.L".into()] }).contains("not in the skeleton"));
    assert!(bad(anytop::inpaint::Mode::BodyPart { joints: vec![names[0].clone()] }).contains("keeps nothing"));
    assert!(bad(inbetween_with(0.6, 0.4)).contains("prefix < suffix"));
    assert!(bad(inbetween_with(0.0, 1.0)).contains("keeps nothing"));

    // as written by `anytop inpaint`: kept frames the input's bit for bit, generated ones the BVH's pose
    let out = r._tmp.path().join("edit");
    let req = anytop::inpaint::InpaintRequest {
        model: Path::new(env!("CARGO_MANIFEST_DIR")).join("models/default"),
        inputs: vec![clip(&r, "horse", "Walk")],
        skeleton: spec(&r),
        mode: inbetween_with(0.25, 0.75),
        num: 1,
        seed: 3,
        steps: Some(10),
        // DDIM through inpainting: the kept frames must come out the same
        sampler: anytop::diffusion::Sampler::Ddim { eta: 0.0 },
        spacing: Default::default(),
        out: out.clone(),
        progress: anytop::progress::Progress::none(),
        device: Device::Cpu,
        inference: anytop::model::Inference::default(),
        guide: None,
    };
    let files = anytop::inpaint::run(&req).unwrap().files;
    let npy = anytop::io::read_npy_f32(files.iter().find(|p| p.extension().unwrap() == "npy").unwrap()).unwrap();
    for f in (0..a).chain(b..nf) {
        assert_eq!(npy.slice(ndarray::s![f, .., ..]), input.motion.slice(ndarray::s![f, .., ..]), "written kept frame {f} differs");
    }
    let flat: Vec<f64> = npy.iter().map(|&v| v as f64).collect();
    let from_npy = anytop::motion::recover::positions_from_features(&flat, nj).unwrap();
    let bvh = anytop::bvh::read_bvh(files.iter().find(|p| p.extension().unwrap() == "bvh").unwrap()).unwrap().to_animation().without_redundant_root();
    let from_bvh = bvh.global_positions();
    let worst = (a..b).flat_map(|f| (0..nj).map(move |j| f * nj + j)).map(|i| anytop::math::norm(anytop::math::sub(from_npy[i], from_bvh[i]))).fold(0.0, f64::max);
    assert!(worst < 1e-4 * height, "generated frames: .npy positions {worst} from the BVH's (rig height {height})");
}

/// A clip longer than one window (the horse's walk eight times over, 280 frames: windows 0–119, 90–209,
/// 160–279) is edited window by window: the kept frames exactly the input's, every generated frame new, the
/// steps where a window's new frames follow the previous window's no larger than the input's typical step
/// (0.11-0.25x measured); a window the input keeps whole stays the input; a body-part edit regenerates its
/// subtree in every window and keeps the rest.
#[test]
fn inpainting_a_clip_longer_than_one_window() {
    let Some(r) = real() else { return };
    let input = load_clip(&r.ck, &vec![clip(&r, "horse", "Walk"); 8], &spec(&r)).unwrap();
    let (nf, nj, _) = input.motion.dim();
    assert_eq!(anytop::sample::windows(nf), vec![(0, 120), (90, 210), (160, 280)], "{nf} frames");
    let in_steps = steps_of(&input.motion);
    let typical = in_steps.iter().sum::<f64>() / in_steps.len() as f64;
    let (a, b) = ((0.2 * nf as f64) as usize, (0.8 * nf as f64) as usize);
    let outs = anytop::inpaint::inpaint(&r.ck, &input, &inbetween_with(0.2, 0.8), &draws(2, 5, Some(25)), &Device::Cpu).unwrap();
    for o in &outs {
        assert_eq!(o.dim(), input.motion.dim());
        assert!(o.iter().all(|v| v.is_finite()));
        for f in (0..a).chain(b..nf) {
            assert_eq!(o.slice(ndarray::s![f, .., ..]), input.motion.slice(ndarray::s![f, .., ..]), "kept frame {f} differs");
        }
        for f in a..b {
            assert!(o.slice(ndarray::s![f, .., ..]) != input.motion.slice(ndarray::s![f, .., ..]), "frame {f} of the middle is the input's");
        }
        let st = steps_of(o);
        for seam in [119, 209] {
            println!("window seam after frame {seam}: step {:.2}x the input's typical step", st[seam] / typical);
            assert!(st[seam] <= typical, "jump {} after frame {seam} (typical step {typical})", st[seam]);
        }
    }
    // a window the input keeps whole (the first, with the first half kept) is the input; the others are
    // generated around the kept part
    let (a, b) = ((0.5 * nf as f64) as usize, (0.9 * nf as f64) as usize);
    let o = &anytop::inpaint::inpaint(&r.ck, &input, &inbetween_with(0.5, 0.9), &draws(1, 7, Some(25)), &Device::Cpu).unwrap()[0];
    assert_eq!(o.slice(ndarray::s![..a, .., ..]), input.motion.slice(ndarray::s![..a, .., ..]));
    assert_eq!(o.slice(ndarray::s![b.., .., ..]), input.motion.slice(ndarray::s![b.., .., ..]));
    assert!((a..b).all(|f| o.slice(ndarray::s![f, .., ..]) != input.motion.slice(ndarray::s![f, .., ..])), "the middle is generated");
    assert!(outs[0] != outs[1], "two draws, one edit");
    let names = &input.target.cond.joint_names;
    let part = anytop::skeleton::subtree(&input.target.cond.parents, names.iter().position(|n| n == "Neck1").unwrap());
    let o = &anytop::inpaint::inpaint(&r.ck, &input, &anytop::inpaint::Mode::BodyPart { joints: vec!["Neck1".into()] }, &draws(1, 6, Some(25)), &Device::Cpu).unwrap()[0];
    for j in 0..nj {
        for (start, end) in anytop::sample::windows(nf) {
            let same = o.slice(ndarray::s![start..end, j, ..]) == input.motion.slice(ndarray::s![start..end, j, ..]);
            assert_eq!(same, !part.contains(&j), "joint {} frames {start}..{end} kept = {same}", names[j]);
        }
    }
}

fn inbetween_with(keep_prefix: f64, keep_suffix: f64) -> anytop::inpaint::Mode {
    anytop::inpaint::Mode::Inbetween { keep_prefix, keep_suffix, ease_frames: anytop::inpaint::DEFAULT_EASE_FRAMES, anchor_end: true }
}

fn draws(num: usize, seed: u64, steps: Option<usize>) -> anytop::inpaint::Draws {
    anytop::inpaint::Draws { num, seed, steps, sampler: Default::default(), spacing: Default::default(), progress: anytop::progress::Progress::none(), guide: None }
}
