//! BVH reading and writing: the hierarchy (joints, offsets, channels, End Sites) and the motion table,
//! exactly as written in the file, plus the conversion to local rotations and translations per frame.
//!
//! Conventions handled: 0, 3 or 6 (any subset of) channels per joint in any order, a per-joint Euler order,
//! position channels on any joint REPLACE its OFFSET (Blender / 3ds Max / Truebones convention), End Sites,
//! leaf JOINTs without End Site, CRLF, tabs, `Frame Time:0.1` and `.0083333`. Every error names the file and
//! the line. See `docs/formats.md`.

mod parse;
mod write;

pub use parse::{parse_bvh, read_bvh};
pub use write::{format_bvh, write_bvh};

use crate::math::{Axis, Quat, Vec3};
use crate::skeleton::Animation;

/// One channel of a BVH joint.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Channel {
    Position(Axis),
    Rotation(Axis),
}

impl Channel {
    pub fn parse(s: &str) -> Option<Channel> {
        let lower = s.to_ascii_lowercase();
        let (axis, kind) = lower.split_at(1.min(lower.len()));
        let axis = match axis {
            "x" => Axis::X,
            "y" => Axis::Y,
            "z" => Axis::Z,
            _ => return None,
        };
        match kind {
            "position" => Some(Channel::Position(axis)),
            "rotation" => Some(Channel::Rotation(axis)),
            _ => None,
        }
    }
    pub fn name(self) -> String {
        match self {
            Channel::Position(a) => format!("{}position", a.letter()),
            Channel::Rotation(a) => format!("{}rotation", a.letter()),
        }
    }
}

/// A node of the hierarchy as written: a ROOT, a JOINT or an End Site.
#[derive(Clone, Debug, PartialEq)]
pub struct BvhJoint {
    pub name: String,
    pub parent: Option<usize>,
    pub offset: Vec3,
    pub channels: Vec<Channel>,
    /// True for `End Site` blocks (no channels). Their `name` is the `#name:` comment if the file has one,
    /// else `<parent>_end_site`.
    pub end_site: bool,
    /// Index of this joint's first channel in a motion row.
    pub first_channel: usize,
}

impl BvhJoint {
    /// The Euler order of this joint's rotation channels, if it has exactly three.
    pub fn euler_order(&self) -> Option<[Axis; 3]> {
        let axes: Vec<Axis> = self.channels.iter().filter_map(|c| if let Channel::Rotation(a) = c { Some(*a) } else { None }).collect();
        (axes.len() == 3).then(|| [axes[0], axes[1], axes[2]])
    }
}

/// A parsed BVH file.
#[derive(Clone, Debug, PartialEq)]
pub struct Bvh {
    /// Hierarchy nodes in file order (depth-first pre-order), End Sites included.
    pub joints: Vec<BvhJoint>,
    pub frame_time: f64,
    pub num_frames: usize,
    /// Row-major `num_frames x num_channels` channel values as written (degrees and file units).
    pub motion: Vec<f64>,
    /// Non-fatal problems found while reading (e.g. more motion rows than `Frames:`).
    pub warnings: Vec<String>,
}

impl Bvh {
    pub fn num_channels(&self) -> usize {
        self.joints.iter().map(|j| j.channels.len()).sum()
    }

    /// Channel values of frame `f`.
    pub fn row(&self, f: usize) -> &[f64] {
        let c = self.num_channels();
        &self.motion[f * c..(f + 1) * c]
    }

    pub fn fps(&self) -> f64 {
        1.0 / self.frame_time
    }

    /// Convert to per-frame local rotations and translations. End Sites with a non-zero offset become
    /// joints (named as in [`BvhJoint::name`]); zero-offset End Sites are dropped. Position channels replace
    /// the corresponding OFFSET component; joints without them use their OFFSET.
    pub fn to_animation(&self) -> Animation {
        let keep: Vec<bool> = self.joints.iter().map(|j| !(j.end_site && j.offset == [0.0; 3])).collect();
        let mut new_index = vec![usize::MAX; self.joints.len()];
        let mut names = Vec::new();
        let mut parents = Vec::new();
        let mut offsets = Vec::new();
        for (i, j) in self.joints.iter().enumerate() {
            if !keep[i] {
                continue;
            }
            new_index[i] = names.len();
            names.push(j.name.clone());
            parents.push(j.parent.map(|p| new_index[p] as i64).unwrap_or(-1));
            offsets.push(j.offset);
        }
        let nj = names.len();
        let mut rotations = Vec::with_capacity(self.num_frames * nj);
        let mut translations = Vec::with_capacity(self.num_frames * nj);
        for f in 0..self.num_frames {
            let row = self.row(f);
            for (i, j) in self.joints.iter().enumerate() {
                if !keep[i] {
                    continue;
                }
                let mut t = j.offset;
                let mut axes = Vec::with_capacity(3);
                let mut angles = Vec::with_capacity(3);
                for (k, c) in j.channels.iter().enumerate() {
                    let v = row[j.first_channel + k];
                    match c {
                        Channel::Position(a) => t[*a as usize] = v,
                        Channel::Rotation(a) => {
                            axes.push(*a);
                            angles.push(v)
                        }
                    }
                }
                let mut q = Quat::IDENTITY;
                for (a, d) in axes.iter().zip(&angles) {
                    q = q * Quat::from_angle_axis(d.to_radians(), a.unit());
                }
                rotations.push(q);
                translations.push(t);
            }
        }
        Animation { names, parents, offsets, rotations, positions: translations, num_frames: self.num_frames }
    }

    /// Build a BVH from local rotations and translations: every joint gets `Xposition Yposition Zposition`
    /// (root, and any joint whose translation differs from its offset in some frame when `all_positions`)
    /// plus three rotation channels in `order`. Leaves get a zero End Site.
    pub fn from_animation(pose: &Animation, frame_time: f64, order: [Axis; 3], all_positions: bool) -> Bvh {
        let nj = pose.names.len();
        let mut has_child = vec![false; nj];
        for &p in &pose.parents {
            if p >= 0 {
                has_child[p as usize] = true;
            }
        }
        let mut joints = Vec::new();
        let mut first = 0;
        let rot_channels: Vec<Channel> = order.iter().map(|a| Channel::Rotation(*a)).collect();
        let pos_channels = [Channel::Position(Axis::X), Channel::Position(Axis::Y), Channel::Position(Axis::Z)];
        let mut bvh_index = vec![0usize; nj];
        // Emit in depth-first pre-order so that the nesting is valid whatever the input order.
        let order_dfs = crate::skeleton::dfs_order(&pose.parents);
        let mut pos_flags = vec![false; nj];
        for &j in &order_dfs {
            let mut channels = Vec::new();
            let with_pos = pose.parents[j] < 0 || all_positions;
            pos_flags[j] = with_pos;
            if with_pos {
                channels.extend_from_slice(&pos_channels);
            }
            channels.extend_from_slice(&rot_channels);
            let n = channels.len();
            bvh_index[j] = joints.len();
            joints.push(BvhJoint {
                name: pose.names[j].clone(),
                parent: if pose.parents[j] < 0 { None } else { Some(bvh_index[pose.parents[j] as usize]) },
                offset: pose.offsets[j],
                channels,
                end_site: false,
                first_channel: first,
            });
            first += n;
            if !has_child[j] {
                joints.push(BvhJoint {
                    name: format!("{}_end_site", pose.names[j]),
                    parent: Some(bvh_index[j]),
                    offset: [0.0; 3],
                    channels: vec![],
                    end_site: true,
                    first_channel: first,
                });
            }
        }
        let mut motion = Vec::with_capacity(pose.num_frames * first);
        for f in 0..pose.num_frames {
            for &j in &order_dfs {
                if pos_flags[j] {
                    motion.extend_from_slice(&pose.positions[f * nj + j]);
                }
                motion.extend_from_slice(&crate::math::quat_to_euler(&order, pose.rotations[f * nj + j]));
            }
        }
        Bvh { joints, frame_time, num_frames: pose.num_frames, motion, warnings: vec![] }
    }
}

#[cfg(test)]
mod tests;
