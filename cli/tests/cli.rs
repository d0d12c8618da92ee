//! The `anytop` binary as a user runs it.

use std::process::Command;

fn anytop() -> Command {
    Command::new(env!("CARGO_BIN_EXE_anytop"))
}

#[test]
fn synth_preprocess_augment_pipeline() {
    let tmp = tempfile::tempdir().unwrap();
    let bvh = tmp.path().join("bvh");
    let ds = tmp.path().join("ds");
    let aug = tmp.path().join("aug");
    assert!(anytop().args(["synth", "--out"]).arg(&bvh).status().unwrap().success());
    let out = anytop().args(["preprocess", "--quiet", "--input"]).arg(&bvh).arg("--out").arg(&ds).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("biped") && stdout.contains("hexapod") && stdout.contains("2 skeletons, 8 clips"), "{stdout}");
    assert!(ds.join("dataset.json").exists());
    let out = anytop().args(["augment", "--variants", "2", "--data"]).arg(&ds).arg("--out").arg(&aug).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let manifest: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(aug.join("dataset.json")).unwrap()).unwrap();
    let augmented = manifest["skeletons"].as_array().unwrap().iter().filter(|s| s.get("augmentation").is_some()).count();
    assert!(augmented >= 2, "{augmented} augmented skeletons");
}

#[test]
fn errors_name_the_file_and_exit_nonzero() {
    let tmp = tempfile::tempdir().unwrap();
    let bad = tmp.path().join("rig__bad.bvh");
    std::fs::write(&bad, "HIERARCHY\nROOT A\n{\nOFFSET 0 0 zero\n").unwrap();
    let out = anytop().args(["preprocess", "--quiet", "--input"]).arg(&bad).arg("--out").arg(tmp.path().join("ds")).output().unwrap();
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("rig__bad.bvh:4:") && err.contains("'zero' is not a number"), "{err}");
    assert!(!tmp.path().join("ds").exists());
    let out = anytop().args(["preprocess", "--input", "/no/such/dir", "--out"]).arg(tmp.path().join("ds")).output().unwrap();
    assert!(String::from_utf8_lossy(&out.stderr).contains("/no/such/dir: no such file or folder"));
}

/// The shipped model on a rig it never saw (a generated quadruped): sample with previews and on the
/// original rig, render, segment, edit, DIFT — and their input errors.
#[test]
fn shipped_model_commands_on_an_unseen_rig() {
    let tmp = tempfile::tempdir().unwrap();
    let rig = tmp.path().join("quadruped.bvh");
    assert!(anytop().args(["synth", "--out"]).arg(tmp.path().join("bvh")).arg("--unseen").arg(&rig).status().unwrap().success());
    let out_dir = tmp.path().join("samples");
    let out = anytop()
        .args(["sample", "--quiet", "--frames", "30", "--num", "1", "--steps", "5", "--preview", "--original-units", "--skeleton"])
        .arg(&rig)
        .arg("--out")
        .arg(&out_dir)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    // a rig given as one clip: the statistics come from it alone, and the user is told what gives better ones
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("normalisation statistics from this one clip") && err.contains("folder of the rig's BVH clips"), "{err}");
    for f in ["quadruped_sample00.npy", "quadruped_sample00.bvh", "quadruped_sample00_on_rig.bvh", "quadruped_sample00.gif"] {
        assert!(out_dir.join(f).exists(), "{f} missing");
    }
    assert!(std::fs::read(out_dir.join("quadruped_sample00.gif")).unwrap().starts_with(b"GIF89a"));
    // the on-rig BVH has the rig file's own header
    let head = |p: &std::path::Path| std::fs::read_to_string(p).unwrap().split("MOTION").next().unwrap().split_whitespace().collect::<Vec<_>>().join(" ");
    let (a, b) = (head(&out_dir.join("quadruped_sample00_on_rig.bvh")), head(&rig));
    assert_eq!(a.split(' ').filter(|w| *w == "JOINT").count(), b.split(' ').filter(|w| *w == "JOINT").count());
    // render a BVH
    let gif = tmp.path().join("rig.gif");
    let out = anytop().arg("render").arg(&rig).arg("--out").arg(&gif).output().unwrap();
    assert!(out.status.success() && gif.exists(), "{}", String::from_utf8_lossy(&out.stderr));
    // segment and edit the rig's own clip
    let out = anytop().args(["segment", "--k", "2", "--input"]).arg(&rig).arg("--out").arg(tmp.path().join("seg")).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stdout).contains("segments"));
    let out = anytop().args(["inpaint", "--quiet", "--steps", "3", "--mode", "inbetween", "--input"]).arg(&rig).arg("--out").arg(tmp.path().join("edit")).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    // errors: unknown joint, layer out of range, a malformed GLB
    let out = anytop().args(["inpaint", "--mode", "body-part", "--joints", "NoSuchJoint", "--input"]).arg(&rig).arg("--out").arg(tmp.path().join("e")).output().unwrap();
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("joint 'NoSuchJoint' is not in the skeleton"));
    let out = anytop().args(["dift", "--layer", "9", "--tgt"]).arg(&rig).arg("--out").arg(tmp.path().join("d")).output().unwrap();
    assert!(String::from_utf8_lossy(&out.stderr).contains("--layer 9 is out of range"), "{}", String::from_utf8_lossy(&out.stderr));
    let glb = tmp.path().join("bad.glb");
    std::fs::write(&glb, b"not a glb").unwrap();
    let out = anytop().arg("import").arg(&glb).arg("--out").arg(tmp.path().join("imp")).output().unwrap();
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("bad.glb: not a valid glTF"));
}
