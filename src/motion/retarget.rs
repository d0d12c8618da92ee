//! Undoing the normalisation: generated features (facing +Z, scaled to the reference bone length, on the
//! ground, rest-relative rotations on world-aligned offsets) → a BVH with the user's own rig header (joint
//! names, order, OFFSETs, channel layout and Euler orders of their file), in their units and facing, with
//! rotations relative to their zero pose, so the clip drops onto the original rig.
//!
//! With `place()`'s forward map `x_n = s (q x_raw - c) - g·Y` (q: rest-pose facing rotation, c: root x/z,
//! s: scale, g: ground height), the inverse is `x_raw = q⁻¹ (x_n / s + c + (g / s)·Y)`. Global rotations
//! on the user's rig are `G_user_j = q⁻¹ G_n_j R_j`, with `G_n` the generated rest-relative globals and `R_j`
//! the globals of the processed rest pose (the IK refit of their rest frame on their OFFSETs, placed, so it
//! includes q): the rest pose maps onto their OFFSETs exactly as preprocessing fitted it.

use crate::bvh::{Bvh, Channel};
use crate::error::{Error, Result};
use crate::math::{Quat, Vec3};
use crate::motion::{FaceJoints, Placement};
use crate::skeleton::Animation;
use std::path::Path;

/// The user's rig and how preprocessing placed it.
pub struct OriginalRig {
    /// The rig's file: header (joints, channels) and its rest frame (frame 0).
    pub bvh: Bvh,
    pub placement: Placement,
    /// Facing rotation of the rest pose (raw → +Z).
    pub facing: Quat,
    /// Index of each raw BVH joint in the processed skeleton (None: a zero-length End Site).
    map: Vec<Option<usize>>,
    /// Global rotations of the processed (placed) rest pose per joint.
    rest_global: Vec<Quat>,
}

impl OriginalRig {
    /// `path`'s frame 0 is the rest pose the features are relative to; `names` are the processed skeleton's.
    /// `bind_rest`: the features rest in the file's bind pose (`PreprocessOptions::bind_rest`), not its
    /// first frame.
    pub fn load(path: &Path, names: &[String], face: &FaceJoints, placement: Placement, bind_rest: bool) -> Result<OriginalRig> {
        let bvh = crate::bvh::read_bvh(path)?;
        let pose = bvh.to_animation();
        let anim = pose.clone().without_redundant_root();
        if anim.names != names || pose.names != names {
            return Err(Error::file(path, "preprocessing restructured this rig (a redundant root was merged), so the clip cannot be written on its original hierarchy"));
        }
        Ok(OriginalRig::from_bvh(bvh, face, placement, bind_rest))
    }

    /// As [`OriginalRig::load`] from a parsed rest-pose BVH, without the hierarchy check: [`OriginalRig::write`]
    /// needs the processed skeleton to be the file's, [`OriginalRig::user_globals`] does not.
    pub fn from_bvh(bvh: Bvh, face: &FaceJoints, placement: Placement, bind_rest: bool) -> OriginalRig {
        let pose = bvh.to_animation();
        let anim = pose.clone().without_redundant_root();
        let anim = if bind_rest { anim.bind_frame() } else { anim };
        // the features' rotations are relative to the processed rest pose: the IK refit of this frame on the
        // file's OFFSETs, placed (its global rotations include the facing rotation q)
        // (over all frames of the file, as preprocessing does: the IK stops on the mean error of all frames)
        let rest = crate::motion::process::rest_pose(&anim, face);
        let facing = Quat::between(crate::motion::process::forward_direction(&anim.slice(0, 1).global_positions(), face), [0.0, 0.0, 1.0]);
        let mut map = Vec::with_capacity(bvh.joints.len());
        let mut k = 0;
        for j in &bvh.joints {
            if j.end_site && j.offset == [0.0; 3] {
                map.push(None);
            } else {
                map.push(Some(k));
                k += 1;
            }
        }
        OriginalRig { bvh, placement, facing, map, rest_global: rest.global }
    }

    /// The generated animation (processed skeleton, normalised space) as global rotations and positions of
    /// the processed joints on the user's rig (`F x J` each): rotations `q⁻¹ G_n R` relative to the file's
    /// zero pose, positions (FK of the animation) in the file's units and facing.
    pub fn user_globals(&self, anim: &Animation) -> Result<(Vec<Quat>, Vec<Vec3>)> {
        let nj = anim.num_joints();
        if nj != self.rest_global.len() {
            return Err(Error::invalid("the generated clip and the original rig have different joint counts"));
        }
        let (gr, gp) = anim.global();
        let qi = self.facing.inverse();
        let rot = gr.iter().enumerate().map(|(i, g)| (qi * *g * self.rest_global[i % nj]).normalized()).collect();
        Ok((rot, gp.into_iter().map(|p| self.to_raw(p)).collect()))
    }

    /// A point of the normalised space in the rig's own units and facing.
    pub fn to_raw(&self, x: Vec3) -> Vec3 {
        let p = &self.placement;
        let s = p.scale;
        self.facing.inverse().rotate([x[0] / s + p.root_xz[0], (x[1] + p.ground_height) / s, x[2] / s + p.root_xz[2]])
    }

    /// The generated animation (processed skeleton, normalised space) on the original rig. `positions`
    /// (`F x J`, normalised: the features' own joint positions) drive the joints whose channels translate
    /// in the user's file (bones that stretch or IK-driven end joints); without it they keep the rest value.
    pub fn write(&self, anim: &Animation, positions: Option<&[Vec3]>, frame_time: f64) -> Result<Bvh> {
        let nj = anim.num_joints();
        if nj != self.rest_global.len() {
            return Err(Error::invalid("the generated clip and the original rig have different joint counts"));
        }
        let (gr, gp) = anim.global();
        let qi = self.facing.inverse();
        let nc = self.bvh.num_channels();
        let mut motion = Vec::with_capacity(anim.num_frames * nc);
        let rest_row = self.bvh.row(0).to_vec();
        for f in 0..anim.num_frames {
            let g_user: Vec<Quat> = (0..nj).map(|j| (qi * gr[f * nj + j] * self.rest_global[j]).normalized()).collect();
            let mut row = rest_row.clone();
            for (k, joint) in self.bvh.joints.iter().enumerate() {
                let Some(j) = self.map[k] else { continue };
                if joint.channels.is_empty() {
                    continue;
                }
                let p = anim.parents[j];
                let local = if p < 0 { g_user[j] } else { g_user[p as usize].inverse() * g_user[j] };
                let order = joint.euler_order();
                let euler = order.map(|o| crate::math::quat_to_euler(&o, local));
                let pos = if p < 0 {
                    Some(self.to_raw(gp[f * nj + j]))
                } else {
                    positions.filter(|ps| ps.len() == anim.num_frames * nj).map(|ps| {
                        let (a, b) = (self.to_raw(ps[f * nj + j]), self.to_raw(ps[f * nj + p as usize]));
                        g_user[p as usize].inverse().rotate(crate::math::sub(a, b))
                    })
                };
                let mut r = 0;
                for (c, ch) in joint.channels.iter().enumerate() {
                    match ch {
                        Channel::Rotation(_) => {
                            if let Some(e) = euler {
                                row[joint.first_channel + c] = e[r];
                            }
                            r += 1;
                        }
                        Channel::Position(a) => {
                            if let Some(v) = pos {
                                row[joint.first_channel + c] = v[*a as usize];
                            }
                        }
                    }
                }
            }
            motion.extend(row);
        }
        Ok(Bvh { joints: self.bvh.joints.clone(), frame_time, num_frames: anim.num_frames, motion, warnings: vec![] })
    }
}
