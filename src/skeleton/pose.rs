//! `Animation`: the one skeleton-pose type — local rotations and translations per frame over a skeleton, with
//! forward kinematics. BVH files read into it ([`crate::bvh::Bvh::to_animation`]) and are written from it.
//! Mirrors Holden's `Animation` as the reference uses it: every joint's local translation comes from
//! `positions` (for most joints this equals the offset), the global transform is `G_parent * (R_j, t_j)`.

use crate::error::{Error, Result};
use crate::math::{add, Quat, Vec3};

#[derive(Clone, Debug)]
pub struct Animation {
    pub names: Vec<String>,
    pub parents: Vec<i64>,
    pub offsets: Vec<Vec3>,
    /// `F x J` local rotations, frame-major.
    pub rotations: Vec<Quat>,
    /// `F x J` local translations, frame-major.
    pub positions: Vec<Vec3>,
    pub num_frames: usize,
}

impl Animation {
    pub fn num_joints(&self) -> usize {
        self.parents.len()
    }

    /// Check the invariants the motion code relies on: the root is joint 0 and every parent precedes its child.
    pub fn check_order(&self) -> Result<()> {
        crate::skeleton::validate_parents(&self.parents)?;
        for (j, &p) in self.parents.iter().enumerate().skip(1) {
            if p as usize >= j {
                return Err(Error::invalid(format!("joint {j} comes before its parent {p}: joints must be in hierarchy order")));
            }
        }
        Ok(())
    }

    /// Global rotations and positions (`F x J` each).
    pub fn global(&self) -> (Vec<Quat>, Vec<Vec3>) {
        let nj = self.num_joints();
        let mut gr = Vec::with_capacity(self.rotations.len());
        let mut gp = Vec::with_capacity(self.rotations.len());
        for f in 0..self.num_frames {
            let base = f * nj;
            for j in 0..nj {
                let (r, t) = (self.rotations[base + j], self.positions[base + j]);
                let p = self.parents[j];
                if p < 0 {
                    gr.push(r);
                    gp.push(t);
                } else {
                    let pq: Quat = gr[base + p as usize];
                    let pp: Vec3 = gp[base + p as usize];
                    gr.push(pq * r);
                    gp.push(add(pp, pq.rotate(t)));
                }
            }
        }
        (gr, gp)
    }

    pub fn global_positions(&self) -> Vec<Vec3> {
        self.global().1
    }

    /// Frames `[begin, end)` as a new animation.
    /// The bind pose: one frame with every joint unrotated and the first frame's local translations (the
    /// pose the header's offsets describe, placed where the clip starts).
    pub fn bind_frame(&self) -> Animation {
        let mut a = self.slice(0, 1);
        a.rotations.fill(Quat::IDENTITY);
        a
    }

    pub fn slice(&self, begin: usize, end: usize) -> Animation {
        let nj = self.num_joints();
        Animation {
            names: self.names.clone(),
            parents: self.parents.clone(),
            offsets: self.offsets.clone(),
            rotations: self.rotations[begin * nj..end * nj].to_vec(),
            positions: self.positions[begin * nj..end * nj].to_vec(),
            num_frames: end - begin,
        }
    }

    /// The reference's "redundant root" fix for Truebones rigs, applied to a pose read from a BVH: when
    /// joint 1 is a zero-offset child of the root, a childless joint 1 is dropped, and a root with that single
    /// child is merged into it (`q1 <- q0 q1`, `t1 <- t0 + q0 t1`), so joint 1 becomes the root.
    pub fn without_redundant_root(self) -> Animation {
        let mut a = self;
        if a.num_joints() > 1 && a.parents[1] == 0 && a.offsets[1].iter().all(|v| v.abs() < 1e-8) {
            let has_children_1 = a.parents.contains(&1);
            let root_children = a.parents.iter().filter(|&&p| p == 0).count();
            if !has_children_1 {
                a = a.without_joint(1);
            } else if root_children == 1 {
                let nj = a.num_joints();
                for f in 0..a.num_frames {
                    let (q0, t0) = (a.rotations[f * nj], a.positions[f * nj]);
                    let (q1, t1) = (a.rotations[f * nj + 1], a.positions[f * nj + 1]);
                    a.rotations[f * nj + 1] = q0 * q1;
                    a.positions[f * nj + 1] = add(t0, q0.rotate(t1));
                }
                a.offsets[1] = add(a.offsets[0], a.offsets[1]);
                a = a.without_joint(0);
            }
        }
        a
    }

    /// Remove joint `k` (which must be a leaf, or the root with exactly one child that becomes the root).
    fn without_joint(&self, k: usize) -> Animation {
        let nj = self.num_joints();
        let keep: Vec<usize> = (0..nj).filter(|&j| j != k).collect();
        let remap = |p: i64| -> i64 {
            if p < 0 || p as usize == k {
                -1
            } else if (p as usize) > k {
                p - 1
            } else {
                p
            }
        };
        let mut rotations = Vec::with_capacity(self.num_frames * (nj - 1));
        let mut positions = Vec::with_capacity(self.num_frames * (nj - 1));
        for f in 0..self.num_frames {
            for &j in &keep {
                rotations.push(self.rotations[f * nj + j]);
                positions.push(self.positions[f * nj + j]);
            }
        }
        Animation {
            names: keep.iter().map(|&j| self.names[j].clone()).collect(),
            parents: keep.iter().map(|&j| remap(self.parents[j])).collect(),
            offsets: keep.iter().map(|&j| self.offsets[j]).collect(),
            rotations,
            positions,
            num_frames: self.num_frames,
        }
    }

    /// Resample from `src_fps` to `dst_fps`: rotations by slerp, translations linearly, the first frame kept.
    pub fn resample(&self, src_fps: f64, dst_fps: f64) -> Animation {
        let nj = self.num_joints();
        let n = self.num_frames;
        if n < 2 || (src_fps - dst_fps).abs() < 1e-9 {
            return self.clone();
        }
        let out_n = (((n - 1) as f64) * dst_fps / src_fps + 1e-9).floor() as usize + 1;
        let mut rotations = Vec::with_capacity(out_n * nj);
        let mut positions = Vec::with_capacity(out_n * nj);
        for i in 0..out_n {
            let t = i as f64 * src_fps / dst_fps;
            let f0 = (t.floor() as usize).min(n - 1);
            let f1 = (f0 + 1).min(n - 1);
            let a = t - f0 as f64;
            for j in 0..nj {
                let (q0, q1) = (self.rotations[f0 * nj + j], self.rotations[f1 * nj + j]);
                rotations.push(slerp(q0, q1, a));
                let (p0, p1) = (self.positions[f0 * nj + j], self.positions[f1 * nj + j]);
                positions.push([p0[0] + (p1[0] - p0[0]) * a, p0[1] + (p1[1] - p0[1]) * a, p0[2] + (p1[2] - p0[2]) * a]);
            }
        }
        Animation { rotations, positions, num_frames: out_n, ..self.clone_skeleton() }
    }

    fn clone_skeleton(&self) -> Animation {
        Animation { names: self.names.clone(), parents: self.parents.clone(), offsets: self.offsets.clone(), rotations: vec![], positions: vec![], num_frames: 0 }
    }
}

/// Spherical linear interpolation along the shorter arc.
pub fn slerp(a: Quat, b: Quat, t: f64) -> Quat {
    let mut d = a.w * b.w + a.x * b.x + a.y * b.y + a.z * b.z;
    let b = if d < 0.0 {
        d = -d;
        -b
    } else {
        b
    };
    if d > 0.9995 {
        return Quat::new(a.w + (b.w - a.w) * t, a.x + (b.x - a.x) * t, a.y + (b.y - a.y) * t, a.z + (b.z - a.z) * t).normalized();
    }
    let th = d.acos();
    let s = th.sin();
    let (wa, wb) = (((1.0 - t) * th).sin() / s, (t * th).sin() / s);
    Quat::new(wa * a.w + wb * b.w, wa * a.x + wb * b.x, wa * a.y + wb * b.y, wa * a.z + wb * b.z)
}
