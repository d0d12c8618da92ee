//! [`Bvh`] → BVH text. Numbers are written in Rust's shortest round-trip form, so reading the output back
//! gives bit-identical values.

use super::Bvh;
use crate::error::Result;
use std::fmt::Write;
use std::path::Path;

/// Shortest decimal text that parses back to exactly `v`.
pub(crate) fn fmt_num(v: f64) -> String {
    let a = v.abs();
    if v == 0.0 {
        "0".to_string()
    } else if (1e-4..1e9).contains(&a) {
        format!("{v}")
    } else {
        format!("{v:e}")
    }
}

/// Render a BVH as text (tabs for indentation, `\n` line ends).
pub fn format_bvh(bvh: &Bvh) -> String {
    let mut s = String::with_capacity(bvh.motion.len() * 10 + 4096);
    s.push_str("HIERARCHY\n");
    let n = bvh.joints.len();
    let mut children: Vec<Vec<usize>> = vec![vec![]; n];
    for (i, j) in bvh.joints.iter().enumerate() {
        if let Some(p) = j.parent {
            children[p].push(i);
        }
    }
    fn emit(b: &Bvh, children: &[Vec<usize>], i: usize, depth: usize, s: &mut String) {
        let ind = "\t".repeat(depth);
        let j = &b.joints[i];
        let o = j.offset;
        if j.end_site {
            let _ = writeln!(s, "{ind}End Site");
            let _ = writeln!(s, "{ind}{{");
            let _ = writeln!(s, "{ind}\tOFFSET {} {} {}", fmt_num(o[0]), fmt_num(o[1]), fmt_num(o[2]));
            let _ = writeln!(s, "{ind}}}");
            return;
        }
        let kw = if j.parent.is_none() { "ROOT" } else { "JOINT" };
        let _ = writeln!(s, "{ind}{kw} {}", j.name);
        let _ = writeln!(s, "{ind}{{");
        let _ = writeln!(s, "{ind}\tOFFSET {} {} {}", fmt_num(o[0]), fmt_num(o[1]), fmt_num(o[2]));
        if !j.channels.is_empty() {
            let names: Vec<String> = j.channels.iter().map(|c| c.name()).collect();
            let _ = writeln!(s, "{ind}\tCHANNELS {} {}", j.channels.len(), names.join(" "));
        }
        for &c in &children[i] {
            emit(b, children, c, depth + 1, s);
        }
        let _ = writeln!(s, "{ind}}}");
    }
    emit(bvh, &children, 0, 0, &mut s);
    s.push_str("MOTION\n");
    let _ = writeln!(s, "Frames: {}", bvh.num_frames);
    let _ = writeln!(s, "Frame Time: {}", fmt_num(bvh.frame_time));
    let c = bvh.num_channels();
    for f in 0..bvh.num_frames {
        let row = &bvh.motion[f * c..(f + 1) * c];
        for (k, v) in row.iter().enumerate() {
            if k > 0 {
                s.push(' ');
            }
            s.push_str(&fmt_num(*v));
        }
        s.push('\n');
    }
    s
}

/// Write a BVH atomically (temp file + rename): a failed write never leaves a partial file.
pub fn write_bvh(bvh: &Bvh, path: impl AsRef<Path>) -> Result<()> {
    crate::io::write_atomic(path.as_ref(), format_bvh(bvh).as_bytes())
}
