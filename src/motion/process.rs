//! BVH animation → the 13-feature representation (`anytop-reference.md` §2.3–2.5), in f64.
//!
//! Steps: facing rotation from four face joints, centring, scaling to the mean SMPL bone length, grounding
//! (all from the rest pose), rotations re-expressed relative to the rest pose, then per frame
//! `[position (3), 6D rotation of the parent (6), velocity (3), foot contact (1)]`.

use super::ik;
use crate::math::{cross, norm, scale, sub, Quat, Vec3};
use crate::skeleton::Animation;

/// `HML_AVG_BONELEN`: mean SMPL bone length; every skeleton is scaled so its mean offset length is this.
pub const MEAN_BONE_LENGTH: f64 = 0.2092142857142857;
pub const FOOT_CONTACT_VEL_THRESH: f64 = 0.002;
pub const FOOT_CONTACT_HEIGHT_THRESH: f64 = 0.3;
/// Clips longer than this are cut into pieces of [`CHUNK_LEN`] frames (the last piece 41..240 frames).
pub const MAX_CLIP_LEN: usize = 240;
pub const CHUNK_LEN: usize = 200;
pub const FEATURE_LEN: usize = 13;
pub const IK_ITERATIONS: usize = 150;
pub const IK_THRESHOLD: f64 = 0.01;

/// The per-skeleton normalisation of all its clips, fixed by the rest pose.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Placement {
    /// Root x/z of the rest pose's frame 0 after the facing rotation (y is 0).
    pub root_xz: Vec3,
    pub scale: f64,
    pub ground_height: f64,
}

/// Which joints define the facing direction: `[right hip, left hip, right shoulder, left shoulder]`.
pub type FaceJoints = [usize; 4];

/// The processed rest pose of a skeleton.
#[derive(Clone, Debug)]
pub struct RestPose {
    /// The processed rest-pose animation (all frames of the rest-pose file).
    pub anim: Animation,
    /// Local rotations of frame 0 (`T_j`), and their global composition (`G_j`).
    pub local: Vec<Quat>,
    pub global: Vec<Quat>,
    /// World-aligned rest offsets from frame 0 (root entry = root position): `cond['offsets']`.
    pub offsets: Vec<Vec3>,
    pub placement: Placement,
    pub ik: ik::IkReport,
}

/// Unit forward direction (y = 0) from the face joints: `cross(up, across)`.
pub fn forward_direction(p: &[Vec3], face: &FaceJoints) -> Vec3 {
    let across = crate::math::add(sub(p[face[0]], p[face[1]]), sub(p[face[2]], p[face[3]]));
    let across = scale(across, 1.0 / norm(across));
    let fwd = cross([0.0, 1.0, 0.0], across);
    scale(fwd, 1.0 / norm(fwd))
}

/// Rotate → centre → scale → ground (`process_anim`). With `fixed = None` the placement is computed from
/// this animation (the rest pose); otherwise the rest pose's placement is reused. The facing rotation is
/// always this animation's own frame 0.
pub fn place(anim: &mut Animation, face: &FaceJoints, fixed: Option<Placement>) -> Placement {
    let nj = anim.num_joints();
    let nf = anim.num_frames;
    // rotate: facing of frame 0 to +Z
    let p0 = first_frame_positions(anim);
    let q = Quat::between(forward_direction(&p0, face), [0.0, 0.0, 1.0]);
    for f in 0..nf {
        anim.rotations[f * nj] = q * anim.rotations[f * nj];
        anim.positions[f * nj] = q.rotate(anim.positions[f * nj]);
    }
    // centre
    let root_xz = fixed.map(|p| p.root_xz).unwrap_or([anim.positions[0][0], 0.0, anim.positions[0][2]]);
    for f in 0..nf {
        let r = &mut anim.positions[f * nj];
        r[0] -= root_xz[0];
        r[2] -= root_xz[2];
    }
    // scale
    let s = fixed.map(|p| p.scale).unwrap_or_else(|| {
        let mean = anim.offsets[1..].iter().map(|o| norm(*o)).sum::<f64>() / (nj - 1).max(1) as f64;
        MEAN_BONE_LENGTH / mean
    });
    anim.positions.iter_mut().for_each(|p| *p = scale(*p, s));
    anim.offsets.iter_mut().for_each(|p| *p = scale(*p, s));
    // ground
    let g = fixed.map(|p| p.ground_height).unwrap_or_else(|| anim.global_positions().iter().map(|p| p[1]).fold(f64::INFINITY, f64::min));
    for f in 0..nf {
        anim.positions[f * nj][1] -= g;
    }
    anim.offsets[0][1] -= g;
    Placement { root_xz, scale: s, ground_height: g }
}

fn first_frame_positions(anim: &Animation) -> Vec<Vec3> {
    anim.slice(0, 1).global_positions()
}

/// Build the rest pose from a rest-pose animation: FK, IK refit on the BVH offsets, then placement.
pub fn rest_pose(raw: &Animation, face: &FaceJoints) -> RestPose {
    let targets = raw.global_positions();
    let (mut anim, report) = ik::animation_from_positions(&targets, raw.num_frames, &raw.names, &raw.parents, &raw.offsets, IK_ITERATIONS, IK_THRESHOLD);
    let placement = place(&mut anim, face, None);
    let nj = anim.num_joints();
    let local: Vec<Quat> = anim.rotations[..nj].to_vec();
    let (grot, gpos) = anim.slice(0, 1).global();
    let offsets = (0..nj).map(|j| if anim.parents[j] < 0 { gpos[j] } else { sub(gpos[j], gpos[anim.parents[j] as usize]) }).collect();
    RestPose { anim, local, global: grot, offsets, placement, ik: report }
}

/// Re-express a placed animation's rotations relative to the rest pose (`compute_rots_from_tpos`):
/// `N_0 = R_0 T_0^-1`, `N_j = G_p R_j T_j^-1 G_p^-1`. The result uses the rest offsets as bone
/// translations (the clip's own translation channels are dropped) and keeps the root trajectory.
pub fn relative_to_rest(anim: &Animation, rest: &RestPose) -> Animation {
    let nj = anim.num_joints();
    let mut rotations = Vec::with_capacity(anim.rotations.len());
    let mut positions = Vec::with_capacity(anim.rotations.len());
    for f in 0..anim.num_frames {
        for j in 0..nj {
            let r = anim.rotations[f * nj + j];
            let p = anim.parents[j];
            if p < 0 {
                rotations.push(r * rest.local[0].inverse());
                positions.push(anim.positions[f * nj]);
            } else {
                let g = rest.global[p as usize];
                rotations.push(g * r * rest.local[j].inverse() * g.inverse());
                positions.push(rest.offsets[j]);
            }
        }
    }
    Animation { names: anim.names.clone(), parents: anim.parents.clone(), offsets: rest.offsets.clone(), rotations, positions, num_frames: anim.num_frames }
}

/// Per-frame heading rotation (about Y) that takes the facing direction to +Z. A frame whose face joints
/// give no horizontal direction (e.g. a vertical across-vector) keeps the previous frame's heading.
pub fn heading_rotations(positions: &[Vec3], nj: usize, face: &FaceJoints) -> Vec<Quat> {
    let mut out: Vec<Option<Quat>> = positions
        .chunks(nj)
        .map(|p| {
            let f = forward_direction(p, face);
            f.iter().all(|v| v.is_finite()).then(|| Quat::between(f, [0.0, 0.0, 1.0]))
        })
        .collect();
    let first_valid = out.iter().flatten().next().copied().unwrap_or(Quat::IDENTITY);
    let mut prev = first_valid;
    for q in out.iter_mut() {
        match q {
            Some(v) => prev = *v,
            None => *q = Some(prev),
        }
    }
    out.into_iter().map(|q| q.expect("filled")).collect()
}

/// The contact rule of the data: a foot joint is in contact when its step to the next frame `d` is short
/// (squared length ≤ [`FOOT_CONTACT_VEL_THRESH`]) and it is low there (`|height|` ≤ [`FOOT_CONTACT_HEIGHT_THRESH`]).
pub fn is_contact(d: Vec3, height: f64) -> bool {
    crate::math::dot(d, d) <= FOOT_CONTACT_VEL_THRESH && height.abs() <= FOOT_CONTACT_HEIGHT_THRESH
}

/// Features `(F-1) x J x 13` (frame-major, f64) of an animation already relative to the rest pose.
pub fn features(anim: &Animation, face: &FaceJoints, foot: &[usize]) -> Vec<f64> {
    let nj = anim.num_joints();
    let nf = anim.num_frames;
    let pos = anim.global_positions();
    let r_rot = heading_rotations(&pos, nj, face);
    let mut is_foot = vec![false; nj];
    foot.iter().for_each(|&j| is_foot[j] = true);
    let mut out = Vec::with_capacity((nf.saturating_sub(1)) * nj * FEATURE_LEN);
    for f in 0..nf.saturating_sub(1) {
        let b = f * nj;
        let root = pos[b];
        for j in 0..nj {
            // 0:3 root-relative position in the heading frame (y absolute)
            let rel = [pos[b + j][0] - root[0], pos[b + j][1], pos[b + j][2] - root[2]];
            out.extend_from_slice(&r_rot[f].rotate(rel));
            // 3:9 6D rotation of the parent's bone (root: heading)
            let rot = if j == 0 { r_rot[f] } else { anim.rotations[b + anim.parents[j] as usize] };
            out.extend_from_slice(&rot.to_cont6d());
            // 9:12 velocity in the next frame's heading
            let d = sub(pos[b + nj + j], pos[b + j]);
            out.extend_from_slice(&r_rot[f + 1].rotate(d));
            // 12 contact
            let c = is_foot[j] && is_contact(d, pos[b + nj + j][1]);
            out.push(if c { 1.0 } else { 0.0 });
        }
    }
    out
}

/// Frame ranges of the pieces a clip of `n` frames is cut into.
pub fn chunks(n: usize) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let mut begin = 0;
    while begin < n {
        let end = if n - begin > MAX_CLIP_LEN { begin + CHUNK_LEN } else { n };
        out.push((begin, end));
        begin = end;
    }
    out
}

/// Features of one clip piece: place with the rest pose's placement, relative rotations, features.
pub fn clip_features(raw_piece: &Animation, rest: &RestPose, face: &FaceJoints, foot: &[usize]) -> Vec<f64> {
    let mut a = raw_piece.clone();
    place(&mut a, face, Some(rest.placement));
    let rel = relative_to_rest(&a, rest);
    features(&rel, face, foot)
}

/// The rest pose's own features, frame 0 (`tpos_first_frame`, `J x 13`).
pub fn rest_features(rest: &RestPose, face: &FaceJoints, foot: &[usize]) -> Vec<f64> {
    let rel = relative_to_rest(&rest.anim, rest);
    let nj = rel.num_joints();
    if rel.num_frames >= 2 {
        features(&rel.slice(0, 2), face, foot)[..nj * FEATURE_LEN].to_vec()
    } else {
        // a single-frame rest pose: duplicate the frame (zero velocity)
        let mut two = rel.slice(0, 1);
        two.rotations.extend(rel.rotations[..nj].to_vec());
        two.positions.extend(rel.positions[..nj].to_vec());
        two.num_frames = 2;
        features(&two, face, foot)
    }
}

/// The height of a rest pose given as its `(J, 13)` features (`tpos_first_frame`): max − min of the joints'
/// y channel (the rig height of `eval`'s body-relative figures).
pub fn rest_pose_height(tpos: ndarray::ArrayView2<f32>) -> f64 {
    let y = tpos.column(1);
    y.iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v)) as f64 - y.iter().fold(f32::INFINITY, |m, &v| m.min(v)) as f64
}
