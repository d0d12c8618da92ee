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
