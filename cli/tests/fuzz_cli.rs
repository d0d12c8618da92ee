//! The front door as a user meets it: numeric flags that are zero, negative, NaN or absurd are refused by
//! the argument parser with the flag's name; inputs that once panicked (a recipe excluding every file of a
//! skeleton, out-of-range recorded draws) and a few corrupted files end with exit code 1 (never a panic's
//! 101), a one-line error naming the file, and no output left behind. The library is fuzzed at length in
//! `tests/fuzz_inputs.rs`; these are the same doors through the binary.

use std::path::Path;
use std::process::{Command, Output};

fn anytop() -> Command {
    Command::new(env!("CARGO_BIN_EXE_anytop"))
}

fn model() -> String {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/default").display().to_string()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Refused with `code`, not a panic, and the message says `needle`.
fn refused(o: &Output, code: i32, needle: &str, what: &str) {
    let e = stderr(o);
    assert_eq!(o.status.code(), Some(code), "{what}: exit status {:?}, stderr: {e}", o.status);
    assert!(!e.contains("panicked"), "{what} panicked: {e}");
    assert!(e.contains(needle), "{what}: the error does not say '{needle}': {e}");
    assert!(e.len() < 1500, "{what}: the error is {} bytes long: {e}", e.len());
}

#[test]
fn numeric_flags_are_validated_at_the_edge() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path().display().to_string();
    let cases: &[(&[&str], &str)] = &[
        (&["train", "--data", &d, "--out", &d, "--batch-size", "0"], "--batch-size"),
        (&["train", "--data", &d, "--out", &d, "--batch-size", "1000000000"], "--batch-size"),
        (&["train", "--data", &d, "--out", &d, "--save-every", "0"], "--save-every"),
        (&["train", "--data", &d, "--out", &d, "--steps", "0"], "--steps"),
        (&["train", "--data", &d, "--out", &d, "--steps=-5"], "--steps"),
        (&["sample", "--skeleton", "horse", "--out", &d, "--steps", "0"], "--steps"),
        (&["sample", "--skeleton", "horse", "--out", &d, "--frames", "1"], "--frames"),
        (&["sample", "--skeleton", "horse", "--out", &d, "--frames", "99999999999"], "--frames"),
        (&["sample", "--skeleton", "horse", "--out", &d, "--num", "0"], "--num"),
        (&["preprocess", "--input", &d, "--out", &d, "--fps", "nan"], "--fps"),
        (&["preprocess", "--input", &d, "--out", &d, "--fps=-30"], "--fps"),
        (&["preprocess", "--input", &d, "--out", &d, "--d-max", "0"], "--d-max"),
        (&["import", "x.glb", "--out", &d, "--scale", "0"], "--scale"),
        (&["import", "x.glb", "--out", &d, "--fps", "inf"], "--fps"),
        (&["eval", "--gt", &d, "--gen", &d, "--repetitions", "0"], "--repetitions"),
        (&["eval", "--gt", &d, "--gen", &d, "--threshold-rel", "NaN"], "--threshold-rel"),
        (&["augment", "--data", &d, "--out", &d, "--variants", "0"], "--variants"),
        (&["loss", "--data", &d, "--batches", "0"], "--batches"),
        (&["inpaint", "--input", "x.npy", "--mode", "inbetween", "--out", &d, "--keep-prefix", "1.5"], "--keep-prefix"),
        (&["inpaint", "--input", "x.npy", "--mode", "inbetween", "--out", &d, "--steps", "0"], "--steps"),
        (&["segment", "--input", "x.npy", "--out", &d, "--k", "0"], "--k"),
        (&["render", "x.bvh", "--out", "x.gif", "--width", "0"], "--width"),
        (&["render", "x.bvh", "--out", "x.gif", "--elevation", "400"], "--elevation"),
    ];
    for (args, flag) in cases {
        let o = anytop().args(*args).output().unwrap();
        refused(&o, 2, flag, &args.join(" "));
    }
    // a dataset that is not there, named
    let none = tmp.path().join("no-dataset");
    let o = anytop().args(["loss", "--quiet", "--model", &model(), "--data"]).arg(&none).output().unwrap();
    refused(&o, 1, "no-dataset", "loss on a missing dataset");
    // the text encoder's dimension is a number too
    let o = anytop().args(["train", "--data", &d, "--out", &d, "--text-encoder", "hash-ngram:0"]).output().unwrap();
    refused(&o, 1, "--text-encoder", "train --text-encoder hash-ngram:0");
}

#[test]
fn inputs_that_once_panicked_get_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let bvh = tmp.path().join("bvh");
    anytop::synth::write_corpus(&bvh).unwrap();
    // a recipe whose exclude list removes every file of a skeleton (panicked in a rayon worker)
    let recipe = tmp.path().join("all-excluded.json");
    std::fs::write(&recipe, r#"{"skeletons": {"biped": {"exclude": ["biped__Idle.bvh", "biped__Walk.bvh", "biped__WalkTurn.bvh", "biped__Run.bvh"]}}}"#).unwrap();
    let ds = tmp.path().join("ds");
    let o = anytop().args(["preprocess", "--quiet", "--input"]).arg(&bvh).arg("--out").arg(&ds).arg("--recipe").arg(&recipe).output().unwrap();
    refused(&o, 1, "all-excluded.json", "preprocess with a recipe excluding every file");
    assert!(stderr(&o).contains("biped"), "{}", stderr(&o));
    assert!(!ds.exists());
    // out-of-range recorded draws for eval
    let o = anytop().args(["preprocess", "--quiet", "--input"]).arg(&bvh).arg("--out").arg(&ds).output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let gen = tmp.path().join("gen");
    std::fs::create_dir_all(&gen).unwrap();
    let m: serde_json::Value = serde_json::from_slice(&std::fs::read(ds.join("dataset.json")).unwrap()).unwrap();
    for (k, c) in m["skeletons"][0]["clips"].as_array().unwrap().iter().enumerate() {
        std::fs::copy(ds.join(c["file"].as_str().unwrap()), gen.join(format!("biped_gen_{k:02}.npy"))).unwrap();
    }
    let draws = tmp.path().join("draws.json");
    let pairs = vec![[100000, 3]; 10];
    let many: Vec<serde_json::Value> = (0..200).map(|_| serde_json::json!({"fn": "np.random.randint", "result": pairs})).collect();
    std::fs::write(&draws, serde_json::to_vec(&many).unwrap()).unwrap();
    let json = tmp.path().join("metrics.json");
    let o = anytop().args(["eval", "--skeletons", "biped", "--gt"]).arg(&ds).arg("--gen").arg(&gen).arg("--rng-draws").arg(&draws).arg("--json").arg(&json).output().unwrap();
    refused(&o, 1, "draws.json", "eval with out-of-range draws");
    assert!(stderr(&o).contains("out of range"), "{}", stderr(&o));
    assert!(!json.exists());
    // a binary glTF given where a BVH is expected: a short error, no JSON chunk quoted
    let glb = tmp.path().join("fake__rig.bvh");
    let mut bytes = b"glTF\x02\x00\x00\x00".to_vec();
    bytes.extend(std::iter::repeat_n(b'{', 100_000));
    std::fs::write(&glb, &bytes).unwrap();
    let o = anytop().args(["preprocess", "--quiet", "--input"]).arg(&glb).arg("--out").arg(tmp.path().join("ds2")).output().unwrap();
    refused(&o, 1, "fake__rig.bvh", "preprocess of a GLB named .bvh");
    let o = anytop().args(["sample", "--model", &model(), "--skeleton"]).arg(&glb).arg("--out").arg(tmp.path().join("s")).output().unwrap();
    refused(&o, 1, "fake__rig.bvh", "sample on a GLB named .bvh");
    assert!(!tmp.path().join("s").exists());
}

/// Deterministically corrupted files through `preprocess`, `sample`, `import` and `eval`: exit 0 or 1, a
/// short error naming the file, no output left behind on failure.
#[test]
fn corrupted_files_through_the_binary() {
    let tmp = tempfile::tempdir().unwrap();
    let bvh = tmp.path().join("bvh");
    let files = anytop::synth::write_corpus(&bvh).unwrap();
    let text = std::fs::read(&files[1]).unwrap();
    let mut seed = 0x5eed_u64;
    let mut next = move || {
        seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (seed >> 33) as usize
    };
    for i in 0..12 {
        let mut b = text.clone();
        match i % 4 {
            0 => b.truncate(next() % b.len()),
            1 => {
                let at = next() % b.len();
                b[at] ^= 0x5a;
            }
            2 => b = String::from_utf8_lossy(&b).replacen("Frames: ", "Frames: 9999999999", 1).into_bytes(),
            _ => b = String::from_utf8_lossy(&b).replacen("OFFSET", "OFFSET 1e308", 1).into_bytes(),
        }
        let input = tmp.path().join(format!("rig__case{i}.bvh"));
        std::fs::write(&input, &b).unwrap();
        let out = tmp.path().join(format!("ds{i}"));
        let o = anytop().args(["preprocess", "--quiet", "--input"]).arg(&input).arg("--out").arg(&out).output().unwrap();
        if !o.status.success() {
            refused(&o, 1, &format!("rig__case{i}.bvh"), &format!("preprocess of corrupted case {i}"));
            assert!(!out.exists(), "case {i}: {} left behind", out.display());
        }
        let s = tmp.path().join(format!("s{i}"));
        let o = anytop()
            .args(["sample", "--quiet", "--frames", "16", "--num", "1", "--steps", "2", "--model", &model(), "--skeleton"])
            .arg(&input)
            .arg("--out")
            .arg(&s)
            .output()
            .unwrap();
        if !o.status.success() {
            refused(&o, 1, &format!("rig__case{i}.bvh"), &format!("sample on corrupted case {i}"));
            assert!(!s.exists(), "case {i}: {} left behind", s.display());
        }
    }
    // a corrupted .npy among the generated clips of eval, a corrupted GLB for import
    let ds = tmp.path().join("ds");
    assert!(anytop().args(["preprocess", "--quiet", "--input"]).arg(&bvh).arg("--out").arg(&ds).status().unwrap().success());
    let gen = tmp.path().join("gen");
    std::fs::create_dir_all(&gen).unwrap();
    let clip = std::fs::read(ds.join("motions").read_dir().unwrap().flatten().map(|e| e.path()).filter(|p| p.display().to_string().contains("biped")).min().unwrap()).unwrap();
    let mut bad = clip.clone();
    bad[40..48].copy_from_slice(b"99999999");
    std::fs::write(gen.join("biped_gen_00.npy"), &bad).unwrap();
    std::fs::write(gen.join("biped_gen_01.npy"), &clip).unwrap();
    let o = anytop().args(["eval", "--gt"]).arg(&ds).arg("--gen").arg(&gen).output().unwrap();
    refused(&o, 1, "biped_gen_00.npy", "eval with a corrupted clip");
    let glb = tmp.path().join("broken.glb");
    std::fs::write(&glb, b"glTF\x02\x00\x00\x00\xff\xff\xff\xff\x0c\x00\x00\x00JSON{\"asset\":[}").unwrap();
    let out = tmp.path().join("imported");
    let o = anytop().arg("import").arg(&glb).arg("--out").arg(&out).output().unwrap();
    refused(&o, 1, "broken.glb", "import of a broken GLB");
    assert!(!out.exists());
}
