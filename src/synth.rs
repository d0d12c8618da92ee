//! Procedurally generated skeletons and motions (a biped and a six-legged critter, walking, turning,
//! idling), written as BVH. Used by `make demo` and tests so that nothing depends on a dataset download.

use crate::bvh::{Bvh, BvhJoint, Channel};
use crate::math::{Axis, Vec3};

struct J {
    name: String,
    parent: Option<usize>,
    offset: Vec3,
}

fn rig_biped() -> Vec<J> {
    let mut v = vec![J { name: "Hips".into(), parent: None, offset: [0.0, 0.95, 0.0] }];
    let mut add = |name: &str, parent: usize, offset: Vec3| {
        v.push(J { name: name.into(), parent: Some(parent), offset });
        v.len() - 1
    };
    for (side, x) in [("Right", -0.1), ("Left", 0.1)] {
        let up = add(&format!("{side}UpLeg"), 0, [x, -0.05, 0.0]);
        let knee = add(&format!("{side}Leg"), up, [0.0, -0.42, 0.0]);
        let foot = add(&format!("{side}Foot"), knee, [0.0, -0.42, 0.0]);
        add(&format!("{side}ToeBase"), foot, [0.0, -0.06, 0.12]);
    }
    let spine = add("Spine", 0, [0.0, 0.12, 0.0]);
    let chest = add("Chest", spine, [0.0, 0.25, 0.0]);
    let neck = add("Neck", chest, [0.0, 0.22, 0.0]);
    add("Head", neck, [0.0, 0.12, 0.03]);
    for (side, x) in [("Right", -0.17), ("Left", 0.17)] {
        let sh = add(&format!("{side}Shoulder"), chest, [x, 0.18, 0.0]);
        let el = add(&format!("{side}ForeArm"), sh, [x * 1.6, 0.0, 0.0]);
        add(&format!("{side}Hand"), el, [x * 1.5, 0.0, 0.0]);
    }
    v
}

fn rig_hexapod() -> Vec<J> {
    let mut v = vec![J { name: "Body".into(), parent: None, offset: [0.0, 0.3, 0.0] }];
    let mut add = |name: &str, parent: usize, offset: Vec3| {
        v.push(J { name: name.into(), parent: Some(parent), offset });
        v.len() - 1
    };
    let head = add("Head", 0, [0.0, 0.05, 0.3]);
    add("Jaw", head, [0.0, -0.04, 0.1]);
    let mut prev = 0;
    for k in 1..=4 {
        prev = add(&format!("Tail{k}"), prev, [0.0, 0.0, -0.15]);
    }
    let names = ["Front", "Mid", "Back"];
    for (i, z) in [0.2, 0.0, -0.2].iter().enumerate() {
        for (side, x) in [("R", -0.12), ("L", 0.12)] {
            let hip = if i == 2 {
                format!("BackUpperLeg.{side}")
            } else if i == 0 {
                format!("FrontShoulder.{side}")
            } else {
                format!("{}Leg.{side}", names[i])
            };
            let a = add(&hip, 0, [x, 0.0, *z]);
            let b = add(&format!("{}Knee.{side}", names[i]), a, [x * 1.5, 0.05, 0.0]);
            add(&format!("{}Foot.{side}", names[i]), b, [x * 0.5, -0.32, 0.0]);
        }
    }
    v
}

/// A clip of `frames` frames at `fps`: `speed` (m/s forward), `turn` (degrees/s), `gait` (cycles/s).
fn clip(rig: &[J], frames: usize, fps: f64, speed: f64, turn: f64, gait: f64, sway: f64) -> Bvh {
    let mut joints = Vec::new();
    let mut first = 0;
    for j in rig {
        let channels = if j.parent.is_none() {
            vec![
                Channel::Position(Axis::X),
                Channel::Position(Axis::Y),
                Channel::Position(Axis::Z),
                Channel::Rotation(Axis::Z),
                Channel::Rotation(Axis::X),
                Channel::Rotation(Axis::Y),
            ]
        } else {
            vec![Channel::Rotation(Axis::Z), Channel::Rotation(Axis::X), Channel::Rotation(Axis::Y)]
        };
        let n = channels.len();
        joints.push(BvhJoint { name: j.name.clone(), parent: j.parent, offset: j.offset, channels, end_site: false, first_channel: first });
        first += n;
    }
    let mut motion = Vec::with_capacity(frames * first);
    let (mut x, mut z, mut yaw) = (0.0f64, 0.0f64, 0.0f64);
    for f in 0..frames {
        let t = f as f64 / fps;
        let ph = std::f64::consts::TAU * gait * t;
        motion.extend_from_slice(&[x, rig[0].offset[1] + 0.02 * (2.0 * ph).sin() * speed.min(1.0), z, 0.0, 2.0 * ph.sin() * sway, yaw]);
        for (k, j) in rig.iter().enumerate().skip(1) {
            let lname = j.name.to_lowercase();
            let side = if lname.contains("left") || lname.ends_with(".l") { 1.0 } else { -1.0 };
            let phase = ph + side * std::f64::consts::FRAC_PI_2 + if lname.contains("mid") { std::f64::consts::PI } else { 0.0 };
            let swing = if lname.contains("upleg") || lname.contains("shoulder") || lname.contains("leg.") { 30.0 * speed.min(1.5) } else { 12.0 };
            let idle = 4.0 * (0.7 * t + k as f64).sin() * sway;
            motion.extend_from_slice(&[idle, swing * phase.sin() * speed.signum().abs().max(0.15), 3.0 * (ph + k as f64).cos() * sway]);
        }
        yaw += turn / fps;
        let h = yaw.to_radians();
        x += speed / fps * h.sin();
        z += speed / fps * h.cos();
    }
    Bvh { joints, frame_time: 1.0 / fps, num_frames: frames, motion, warnings: vec![] }
}

fn rig_quadruped() -> Vec<J> {
    let mut v = vec![J { name: "Pelvis".into(), parent: None, offset: [0.0, 0.5, 0.0] }];
    let mut add = |name: &str, parent: usize, offset: Vec3| {
        v.push(J { name: name.into(), parent: Some(parent), offset });
        v.len() - 1
    };
    let spine = add("Spine", 0, [0.0, 0.02, 0.3]);
    let neck = add("Neck", spine, [0.0, 0.12, 0.2]);
    add("Head", neck, [0.0, 0.08, 0.12]);
    add("Tail", 0, [0.0, 0.0, -0.25]);
    for (side, x) in [("Right", -0.1), ("Left", 0.1)] {
        let t = add(&format!("{side}Thigh"), 0, [x, -0.05, 0.0]);
        let k = add(&format!("{side}Shin"), t, [0.0, -0.22, 0.02]);
        add(&format!("{side}HindFoot"), k, [0.0, -0.22, -0.02]);
        let s = add(&format!("{side}Shoulder"), spine, [x, -0.05, 0.0]);
        let e = add(&format!("{side}Forearm"), s, [0.0, -0.22, 0.0]);
        add(&format!("{side}FrontFoot"), e, [0.0, -0.2, 0.02]);
    }
    v
}

/// A quadruped walk whose rig is not in [`corpus`]: for trying `sample` on an unseen topology.
pub fn unseen_rig_clip() -> Bvh {
    clip(&rig_quadruped(), 90, 30.0, 0.8, 10.0, 1.2, 0.5)
}

/// The generated corpus: `(file name, bvh)` pairs named `<rig>__<clip>.bvh`.
pub fn corpus() -> Vec<(String, Bvh)> {
    let mut out = Vec::new();
    for (rig_name, rig) in [("biped", rig_biped()), ("hexapod", rig_hexapod())] {
        for (clip_name, frames, speed, turn, gait, sway) in
            [("Idle", 90, 0.0, 0.0, 0.5, 1.0), ("Walk", 120, 1.0, 0.0, 1.0, 0.5), ("WalkTurn", 150, 1.0, 45.0, 1.0, 0.5), ("Run", 90, 2.5, -20.0, 2.0, 0.3)]
        {
            out.push((format!("{rig_name}__{clip_name}.bvh"), clip(&rig, frames, 30.0, speed, turn, gait, sway)));
        }
    }
    out
}

/// Write [`corpus`] into `dir`.
pub fn write_corpus(dir: &std::path::Path) -> crate::Result<Vec<std::path::PathBuf>> {
    let mut paths = Vec::new();
    for (name, bvh) in corpus() {
        let p = dir.join(name);
        crate::bvh::write_bvh(&bvh, &p)?;
        paths.push(p);
    }
    Ok(paths)
}
