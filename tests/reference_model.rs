//! The denoiser against the official PyTorch model (`../shared/reference/model`): same initial weights,
//! same inputs, x0 and every layer's output.

mod common;
use anytop::model::{AnyTop, Conditions, ModelConfig};
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use std::path::Path;

fn load(p: &Path) -> (Vec<f32>, Vec<usize>) {
    let a = anytop::io::read_npy_f32(p).unwrap();
    (a.iter().copied().collect(), a.shape().to_vec())
}

fn tensor(p: &Path) -> Tensor {
    let (v, s) = load(p);
    Tensor::from_vec(v, s, &Device::Cpu).unwrap()
}

fn ints(p: &Path) -> Vec<i64> {
    common::npy_i64(p)
}

struct Case {
    x: Tensor,
    t: Vec<u32>,
    c: Conditions,
}

fn case(dir: &Path, a: &Path, nj: usize) -> Case {
    let pick = |name: &str| if dir.join(name).exists() { dir.join(name) } else { a.join(name) };
    let x = tensor(&pick("x_t.npy")).narrow(1, 0, nj).unwrap().permute((0, 3, 1, 2)).unwrap().contiguous().unwrap();
    let t: Vec<u32> = ints(&pick("timesteps.npy")).iter().map(|&v| v as u32).collect();
    let jj = |name: &str| tensor(&pick(name)).narrow(1, 0, nj).unwrap().narrow(2, 0, nj).unwrap().to_dtype(DType::U32).unwrap();
    let c = Conditions {
        tpos: tensor(&pick("y_tpos_first_frame.npy")).narrow(1, 0, nj).unwrap(),
        names: tensor(&pick("y_joints_names_embs.npy")).narrow(1, 0, nj).unwrap(),
        graph_dist: jj("y_graph_dist.npy"),
        relations: jj("y_joints_relations.npy"),
        n_joints: ints(&pick("y_n_joints.npy")).iter().map(|&v| v as usize).collect(),
        lengths: ints(&pick("y_lengths.npy")).iter().map(|&v| v as usize).collect(),
        crop_start: ints(&pick("y_crop_start_ind.npy")).iter().map(|&v| v as usize).collect(),
        x_self: None,
    };
    Case { x, t, c }
}

fn model(shared: &Path) -> (AnyTop, VarMap) {
    let mut vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let m = AnyTop::new(&ModelConfig::default(), vb).unwrap();
    AnyTop::load_weights(&mut vm, &shared.join("reference/model/anytop_init.safetensors")).unwrap();
    (m, vm)
}

fn rel_err(ours: &Tensor, gold: &Tensor) -> f32 {
    let d = (ours - gold).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
    let s = gold.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
    d / s
}

#[test]
fn case_a_x0_and_layers_match() {
    let Some(shared) = common::shared() else { return };
    let dir = shared.join("reference/model/caseA");
    let (m, _vm) = model(&shared);
    let k = case(&dir, &dir, 40);
    let out = m.forward(&k.x, &k.t, &k.c, None, true).unwrap();
    let gold_in = tensor(&dir.join("input_process_out_sample0_validjoints.npy"));
    let e = rel_err(&out.input.unwrap().get(0).unwrap(), &gold_in);
    assert!(e < 1e-5, "input tokens rel err {e}");
    for l in 0..4 {
        let gold = tensor(&dir.join(format!("layer{l}_out_validjoints.npy"))).permute((1, 0, 2, 3)).unwrap();
        let e = rel_err(&out.layers[l], &gold);
        assert!(e < 1e-4, "layer {l} rel err {e}");
    }
    let gold = tensor(&dir.join("x0_pred.npy")).narrow(1, 0, 40).unwrap().permute((0, 3, 1, 2)).unwrap();
    let e = rel_err(&out.x0, &gold);
    assert!(e < 1e-4, "x0 rel err {e}");
}

#[test]
fn case_b_lengths_and_crop_offsets() {
    let Some(shared) = common::shared() else { return };
    let a = shared.join("reference/model/caseA");
    let dir = shared.join("reference/model/caseB");
    let (m, _vm) = model(&shared);
    let k = case(&dir, &a, 40);
    assert_eq!(k.c.crop_start, vec![7, 23]);
    let gold = tensor(&dir.join("x0_pred.npy")).narrow(1, 0, 40).unwrap().permute((0, 3, 1, 2)).unwrap();
    // The reference encodes both samples with sample 0's crop offset (a bug). Sample 0 is unaffected:
    let out = m.forward(&k.x, &k.t, &k.c, None, false).unwrap();
    let e = rel_err(&out.x0.get(0).unwrap(), &gold.get(0).unwrap());
    assert!(e < 1e-4, "sample 0 rel err {e}");
    // Feeding sample 1 with offset 7 reproduces the reference's (buggy) output on its 33 valid frames ...
    let mut c = k.c.clone();
    c.crop_start = vec![7, 7];
    let bug = m.forward(&k.x, &k.t, &c, None, false).unwrap();
    let valid = |t: &Tensor| t.get(1).unwrap().narrow(0, 0, 33).unwrap();
    let e = rel_err(&valid(&bug.x0), &valid(&gold));
    assert!(e < 1e-4, "sample 1 with the reference's offset: rel err {e}");
    // ... while our per-sample offset (23) gives a different, correct encoding.
    let e = rel_err(&valid(&out.x0), &valid(&gold));
    assert!(e > 1e-3, "per-sample crop offsets must change sample 1 (rel diff {e})");
}
