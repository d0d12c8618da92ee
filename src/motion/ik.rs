//! Basic inverse kinematics (Holden's `BasicInverseKinematics` as the reference's `animation_from_positions`
//! calls it, `anytop-reference.md` §9): rebuild joint rotations from global joint positions on a skeleton
//! with fixed offsets. The official rest pose and BVH export depend on every detail, so this is a faithful
//! port; only the cost differs (after updating joint `j` we recompute `j`'s subtree, not the whole skeleton,
//! which gives the same numbers).

use crate::math::{cross, dot, norm, scale, sub, Quat, Vec3};
use crate::skeleton::Animation;

/// Result of an IK solve.
#[derive(Clone, Debug)]
pub struct IkReport {
    pub iterations: usize,
    /// Mean position error after each iteration.
    pub errors: Vec<f64>,
}

/// Fit rotations so that FK of (`offsets`, rotations) matches `targets` (`F x J` global positions).
/// Starts from identity rotations with every local translation = offset and the root at the target;
/// stops after `max_iterations` or when the mean error over all frames and joints is `<= threshold`.
pub fn animation_from_positions(
    targets: &[Vec3],
    num_frames: usize,
    names: &[String],
    parents: &[i64],
    offsets: &[Vec3],
    max_iterations: usize,
    threshold: f64,
) -> (Animation, IkReport) {
    let nj = parents.len();
    let mut positions = Vec::with_capacity(num_frames * nj);
    for f in 0..num_frames {
        for j in 0..nj {
            positions.push(if j == 0 { targets[f * nj] } else { offsets[j] });
        }
    }
    let mut anim =
        Animation { names: names.to_vec(), parents: parents.to_vec(), offsets: offsets.to_vec(), rotations: vec![Quat::IDENTITY; num_frames * nj], positions, num_frames };
    let report = basic_ik(&mut anim, targets, max_iterations, threshold);
    (anim, report)
}

/// Run the basic IK on an existing animation in place.
pub fn basic_ik(anim: &mut Animation, targets: &[Vec3], max_iterations: usize, threshold: f64) -> IkReport {
    let nj = anim.num_joints();
    let nf = anim.num_frames;
    let children = crate::skeleton::children_of(&anim.parents);
    let (mut grot, mut gpos) = anim.global();
    let mut errors = Vec::new();
    let mut dirty = vec![false; nj];
    let mut rots: Vec<Quat> = Vec::new();
    for _ in 0..max_iterations {
        for j in 0..nj {
            let c = &children[j];
            if c.is_empty() {
                continue;
            }
            // children with a usable bone (frame-0 length > 1e-4) take part in the average. The reference
            // filters only multi-child joints; a zero-length single bone there yields a non-unit quaternion
            // (angle pi/2 about a zero axis) that shrinks the joint's rotation every iteration until it
            // underflows to NaN, so we skip such bones too.
            let kept: Vec<usize> = c.iter().copied().filter(|&k| norm(sub(gpos[k], gpos[j])) > 1e-4).collect();
            if kept.is_empty() {
                continue;
            }
            if c.len() > 1 {
                let all_zero = (0..nf).all(|f| c.iter().all(|&k| sub(gpos[f * nj + k], gpos[f * nj + j]) == [0.0; 3] && sub(targets[f * nj + k], targets[f * nj + j]) == [0.0; 3]));
                if all_zero {
                    continue;
                }
            }
            for f in 0..nf {
                let b = f * nj;
                let ginv = grot[b + j].inverse();
                rots.clear();
                for &k in &kept {
                    let jd = sub(gpos[b + k], gpos[b + j]);
                    let dd = sub(targets[b + k], targets[b + j]);
                    if norm(dd) < 1e-12 {
                        // target bone of zero length: no direction to match (the reference gets a
                        // non-unit quaternion here)
                        rots.push(Quat::IDENTITY);
                        continue;
                    }
                    let jd = scale(jd, 1.0 / (norm(jd) + 1e-20));
                    let dd = scale(dd, 1.0 / (norm(dd) + 1e-20));
                    let angle = dot(jd, dd).clamp(-1.0, 1.0).acos();
                    let axis = ginv.rotate(cross(jd, dd));
                    let axis = scale(axis, 1.0 / (norm(axis) + 1e-10));
                    rots.push(Quat::from_angle_axis(angle, axis));
                }
                let avg = if rots.len() == 1 {
                    rots[0]
                } else {
                    let mut m = [0.0; 3];
                    for q in &rots {
                        let l = q.log();
                        m = [m[0] + l[0], m[1] + l[1], m[2] + l[2]];
                    }
                    Quat::exp(scale(m, 1.0 / rots.len() as f64))
                };
                anim.rotations[b + j] = anim.rotations[b + j] * avg;
            }
            update_subtree(anim, j, &mut dirty, &mut grot, &mut gpos);
        }
        let err = mean_error(&gpos, targets);
        errors.push(err);
        if err <= threshold {
            break;
        }
    }
    IkReport { iterations: errors.len(), errors }
}

/// Recompute the global transforms of `j` and its descendants (parents precede children).
fn update_subtree(anim: &Animation, j: usize, dirty: &mut [bool], grot: &mut [Quat], gpos: &mut [Vec3]) {
    let nj = anim.num_joints();
    dirty.iter_mut().for_each(|d| *d = false);
    dirty[j] = true;
    for k in j + 1..nj {
        let p = anim.parents[k];
        dirty[k] = p >= 0 && dirty[p as usize];
    }
    for f in 0..anim.num_frames {
        let b = f * nj;
        for k in j..nj {
            if !dirty[k] {
                continue;
            }
            let (r, t) = (anim.rotations[b + k], anim.positions[b + k]);
            let p = anim.parents[k];
            if p < 0 {
                grot[b + k] = r;
                gpos[b + k] = t;
            } else {
                let pq = grot[b + p as usize];
                grot[b + k] = pq * r;
                gpos[b + k] = crate::math::add(gpos[b + p as usize], pq.rotate(t));
            }
        }
    }
}

fn mean_error(a: &[Vec3], b: &[Vec3]) -> f64 {
    a.iter().zip(b).map(|(x, y)| norm(sub(*x, *y))).sum::<f64>() / a.len() as f64
}

/// FABRIK on one chain of points (`points[0]` fixed, `points[n-1]` the effector): moves the points towards
/// `target` keeping every segment's length; a target out of reach stretches the chain towards it. Starting
/// from the current points keeps the chain's bend (a knee stays a knee). Returns the effector's distance to
/// the target.
pub fn fabrik(points: &mut [Vec3], target: Vec3, iterations: usize, tolerance: f64) -> f64 {
    let n = points.len();
    if n < 2 {
        return points.first().map(|p| norm(sub(*p, target))).unwrap_or(0.0);
    }
    let lengths: Vec<f64> = points.windows(2).map(|w| norm(sub(w[1], w[0]))).collect();
    let toward = |from: Vec3, to: Vec3, len: f64| -> Vec3 {
        let d = sub(to, from);
        let l = norm(d);
        if l < 1e-12 {
            from
        } else {
            crate::math::add(from, scale(d, len / l))
        }
    };
    let base = points[0];
    if norm(sub(target, base)) >= lengths.iter().sum::<f64>() {
        for i in 0..n - 1 {
            points[i + 1] = toward(points[i], target, lengths[i]);
        }
        return norm(sub(points[n - 1], target));
    }
    for _ in 0..iterations {
        if norm(sub(points[n - 1], target)) <= tolerance {
            break;
        }
        points[n - 1] = target;
        for i in (0..n - 1).rev() {
            points[i] = toward(points[i + 1], points[i], lengths[i]);
        }
        points[0] = base;
        for i in 0..n - 1 {
            points[i + 1] = toward(points[i], points[i + 1], lengths[i]);
        }
    }
    norm(sub(points[n - 1], target))
}
