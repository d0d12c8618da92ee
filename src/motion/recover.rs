//! The inverse of the feature encoding: features `(F, J, 13)` → global joint positions (root trajectory
//! integrated from the root velocities), and features → per-joint rotations → an animation / BVH.
//!
//! Both decoders share the root trajectory, so for features produced by [`super::process`] they give the
//! same joint positions (checked in tests on a turning clip). The reference's rotation decoder
//! (`recover_from_bvh_rot_np`, commented out there) applies the inverse heading to the root's world
//! rotation, which is wrong for any clip that turns; we use the stored world rotation as it is.

use super::FEATURE_LEN;
use crate::bvh::Bvh;
use crate::error::{Error, Result};
use crate::math::{Axis, Quat, Vec3};
use crate::skeleton::Animation;

fn rot6d(feats: &[f64], f: usize, j: usize, nj: usize) -> Quat {
    let b = (f * nj + j) * FEATURE_LEN + 3;
    Quat::from_cont6d([feats[b], feats[b + 1], feats[b + 2], feats[b + 3], feats[b + 4], feats[b + 5]])
}

fn vec3(feats: &[f64], f: usize, j: usize, nj: usize, c: usize) -> Vec3 {
    let b = (f * nj + j) * FEATURE_LEN + c;
    [feats[b], feats[b + 1], feats[b + 2]]
}

fn check(feats: &[f64], nj: usize) -> Result<usize> {
    if nj == 0 || !feats.len().is_multiple_of(nj * FEATURE_LEN) {
        return Err(Error::invalid(format!("{} feature values are not a whole number of {nj}x13 frames", feats.len())));
    }
    Ok(feats.len() / (nj * FEATURE_LEN))
}

/// Heading rotations and the integrated root trajectory (frame 0 at x = z = 0).
pub fn root_trajectory(feats: &[f64], nj: usize) -> Result<(Vec<Quat>, Vec<Vec3>)> {
    let nf = check(feats, nj)?;
    let heading: Vec<Quat> = (0..nf).map(|f| rot6d(feats, f, 0, nj)).collect();
    let mut root = Vec::with_capacity(nf);
    let mut xz = [0.0, 0.0, 0.0];
    for f in 0..nf {
        if f > 0 {
            let v = vec3(feats, f - 1, 0, nj, 9);
            let d = heading[f].inverse().rotate([v[0], 0.0, v[2]]);
            xz = [xz[0] + d[0], 0.0, xz[2] + d[2]];
        }
        root.push([xz[0], feats[(f * nj) * FEATURE_LEN + 1], xz[2]]);
    }
    Ok((heading, root))
}

/// Global joint positions `F x J` from the position channels and the root trajectory.
pub fn positions_from_features(feats: &[f64], nj: usize) -> Result<Vec<Vec3>> {
    let (heading, root) = root_trajectory(feats, nj)?;
    let mut out = Vec::with_capacity(root.len() * nj);
    for (f, (h, r)) in heading.iter().zip(&root).enumerate() {
        let inv = h.inverse();
        out.push(*r);
        for j in 1..nj {
            let p = inv.rotate(vec3(feats, f, j, nj, 0));
            out.push([p[0] + r[0], p[1], p[2] + r[2]]);
        }
    }
    Ok(out)
}

/// Rest-relative local rotations from the rotation channels: joint `p`'s rotation is stored in each child's
/// slot (the first child is used); leaves keep the identity (their rotation is not encoded). With the rest
/// offsets and the root trajectory this is an animation whose FK reproduces [`positions_from_features`].
pub fn animation_from_features(feats: &[f64], names: &[String], parents: &[i64], rest_offsets: &[Vec3]) -> Result<Animation> {
    let nj = parents.len();
    if names.len() != nj || rest_offsets.len() != nj {
        return Err(Error::invalid("skeleton arrays disagree in length"));
    }
    let (_, root) = root_trajectory(feats, nj)?;
    let nf = root.len();
    let ch = crate::skeleton::children_of(parents);
    let mut rotations = Vec::with_capacity(nf * nj);
    let mut positions = Vec::with_capacity(nf * nj);
    for (f, r) in root.iter().enumerate() {
        for j in 0..nj {
            rotations.push(match ch[j].first() {
                Some(&c) => rot6d(feats, f, c, nj),
                None => Quat::IDENTITY,
            });
            positions.push(if j == 0 { *r } else { rest_offsets[j] });
        }
    }
    Ok(Animation { names: names.to_vec(), parents: parents.to_vec(), offsets: rest_offsets.to_vec(), rotations, positions, num_frames: nf })
}

/// The features of the pose the rotation channels show: `feats` with the non-root position channels (0:3)
/// replaced by the forward kinematics of its rotations on `rest_offsets` (root-relative, in the heading
/// frame, as [`super::process::features`] writes them) and the velocity channels (9:12) by that pose's
/// displacement to the next frame (in the next frame's heading, as the encoder); returns them and the world
/// positions (`F x J`). Left as they are: the root's horizontal velocity (9, 11: the root's path is their
/// integral, the same either way), every rotation and contact channel, and the last frame's velocities (they
/// need the frame after it, which the clip does not have). For processed data nothing changes; a generated
/// clip's position and velocity channels are separate outputs of the model and need not agree with its
/// rotations, which are what its BVH shows.
pub fn posed_features(feats: &[f64], names: &[String], parents: &[i64], rest_offsets: &[Vec3]) -> Result<(Vec<f64>, Vec<Vec3>)> {
    let nj = parents.len();
    let anim = animation_from_features(feats, names, parents, rest_offsets)?;
    let pos = anim.global_positions();
    let (heading, root) = root_trajectory(feats, nj)?;
    let nf = root.len();
    let mut out = feats.to_vec();
    for (f, (h, r)) in heading.iter().zip(&root).enumerate() {
        for j in 0..nj {
            let b = (f * nj + j) * FEATURE_LEN;
            if j > 0 {
                let p = pos[f * nj + j];
                out[b..b + 3].copy_from_slice(&h.rotate([p[0] - r[0], p[1], p[2] - r[2]]));
            }
            if f + 1 < nf {
                let (p, q) = (pos[f * nj + j], pos[(f + 1) * nj + j]);
                let v = heading[f + 1].rotate([q[0] - p[0], q[1] - p[1], q[2] - p[2]]);
                if j == 0 {
                    out[b + 10] = v[1];
                } else {
                    out[b + 9..b + 12].copy_from_slice(&v);
                }
            }
        }
    }
    Ok((out, pos))
}

/// Features → BVH: rest-relative rotations on the world-aligned rest offsets (the reference's processed
/// BVH convention), `Zrotation Yrotation Xrotation`, positions on the root only, the given frame time.
pub fn bvh_from_features(feats: &[f64], names: &[String], parents: &[i64], rest_offsets: &[Vec3], frame_time: f64) -> Result<Bvh> {
    let mut anim = animation_from_features(feats, names, parents, rest_offsets)?;
    anim.offsets[0] = [0.0; 3];
    Ok(Bvh::from_animation(&anim, frame_time, [Axis::Z, Axis::Y, Axis::X], false))
}
