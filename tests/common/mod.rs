//! Helpers shared by the integration tests.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

/// `../shared` beside the checkout, if present (CI and development machines have it; a fresh clone may not).
pub fn shared() -> Option<PathBuf> {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared");
    if p.join("reference").is_dir() {
        Some(p)
    } else {
        eprintln!("note: ../shared not found, skipping reference checks");
        None
    }
}

/// Copy a folder and everything under it (e.g. a training run, to resume it two ways).
pub fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap().flatten() {
        let (p, t) = (e.path(), to.join(e.file_name()));
        if p.is_dir() {
            copy_dir(&p, &t);
        } else {
            std::fs::copy(&p, &t).unwrap();
        }
    }
}

pub fn npy_f64(p: &Path) -> Vec<f64> {
    anytop::io::read_npy_f64(p).unwrap_or_else(|e| panic!("{e}")).into_iter().collect()
}

pub fn npy_f32(p: &Path) -> Vec<f32> {
    anytop::io::read_npy_f32(p).unwrap_or_else(|e| panic!("{e}")).into_iter().collect()
}

pub fn npy_i64(p: &Path) -> Vec<i64> {
    anytop::io::read_npy_i64(p).unwrap_or_else(|e| panic!("{e}")).into_iter().collect()
}

/// Max |a-b| per channel of a `... x 13` array.
pub fn max_diff_per_channel(a: &[f32], b: &[f32], channels: usize) -> Vec<f32> {
    assert_eq!(a.len(), b.len(), "length mismatch");
    let mut w = vec![0f32; channels];
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        w[i % channels] = w[i % channels].max((x - y).abs());
    }
    w
}

pub fn assert_close(name: &str, a: &[f32], b: &[f32], tol: f32) {
    assert_eq!(a.len(), b.len(), "{name}: length {} vs {}", a.len(), b.len());
    let (i, d) = a.iter().zip(b).map(|(x, y)| (x - y).abs()).enumerate().fold((0, 0f32), |m, (i, d)| if d > m.1 { (i, d) } else { m });
    assert!(d <= tol, "{name}: max |diff| {d} at {i} (ours {}, reference {}) > {tol}", a[i], b[i]);
}

/// A minimal generated BVH: a chain root→spine→head plus two legs and two arms, `frames` frames of a sway.
pub fn synthetic_bvh(frames: usize, frame_time: f64) -> String {
    let mut s = String::from("HIERARCHY\nROOT Hips\n{\n  OFFSET 0 1 0\n  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n");
    let leg = |side: &str, x: f64| {
        format!(
            "  JOINT {side}UpLeg\n  {{\n    OFFSET {x} -0.1 0\n    CHANNELS 3 Zrotation Xrotation Yrotation\n    JOINT {side}Leg\n    {{\n      OFFSET 0 -0.45 0\n      CHANNELS 3 Zrotation Xrotation Yrotation\n      JOINT {side}Foot\n      {{\n        OFFSET 0 -0.4 0.05\n        CHANNELS 3 Zrotation Xrotation Yrotation\n        End Site\n        {{\n          OFFSET 0 -0.05 0.15\n        }}\n      }}\n    }}\n  }}\n"
        )
    };
    s += &leg("Right", -0.15);
    s += &leg("Left", 0.15);
    s += "  JOINT Spine\n  {\n    OFFSET 0 0.3 0\n    CHANNELS 3 Zrotation Xrotation Yrotation\n";
    for (side, x) in [("Right", -0.2), ("Left", 0.2)] {
        s += &format!("    JOINT {side}Shoulder\n    {{\n      OFFSET {x} 0.25 0\n      CHANNELS 3 Zrotation Xrotation Yrotation\n      JOINT {side}Hand\n      {{\n        OFFSET {x} -0.2 0\n        CHANNELS 3 Zrotation Xrotation Yrotation\n        End Site\n        {{\n          OFFSET 0 0 0\n        }}\n      }}\n    }}\n");
    }
    s += "    JOINT Head\n    {\n      OFFSET 0 0.3 0.05\n      CHANNELS 3 Zrotation Xrotation Yrotation\n      End Site\n      {\n        OFFSET 0 0.15 0\n      }\n    }\n  }\n}\n";
    s += &format!("MOTION\nFrames: {frames}\nFrame Time: {frame_time}\n");
    let nch = 6 + 3 * 12;
    for f in 0..frames {
        let t = f as f64 * frame_time;
        let mut row = vec![0.0; nch];
        row[0] = 0.3 * t; // walk forward in x... and turn
        row[1] = 1.0 + 0.02 * (6.0 * t).sin();
        row[2] = 0.8 * t;
        row[5] = 40.0 * t; // yaw (Yrotation is the third rotation channel)
        for j in 0..12 {
            row[6 + 3 * j + 1] = 25.0 * (4.0 * t + j as f64).sin();
        }
        s += &row.iter().map(|v| format!("{v}")).collect::<Vec<_>>().join(" ");
        s.push('\n');
    }
    s
}
