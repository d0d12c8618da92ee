//! Topology conditions: joint relations and clipped graph distances (reference §2.6) and kinematic chains
//! (§2.7).

use super::{children_of, topological_order};
use rayon::prelude::*;

/// Relation of joint `j` with respect to joint `i` (row `i`, column `j`), with the reference's codes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum Relation {
    SelfLoop = 0,
    Parent = 1,
    Child = 2,
    Sibling = 3,
    NoRelation = 4,
    /// Replaces `SelfLoop` on the diagonal of joints without children.
    EndEffector = 5,
}

/// Rows below this size are computed serially: rayon's task overhead exceeds the work.
const PAR_MIN_JOINTS: usize = 96;

/// `J x J` relation codes, row-major: `rel[i*J + j]` is the relation of `j` w.r.t. `i` —
/// 0 self, 1 `j` is `i`'s parent, 2 `j` is `i`'s child, 3 sibling, 4 none, 5 end effector (diagonal of leaves).
pub fn joint_relations(parents: &[i64]) -> Vec<u8> {
    let n = parents.len();
    let mut has_child = vec![false; n];
    for &p in parents {
        if p >= 0 {
            has_child[p as usize] = true;
        }
    }
    let mut out = vec![0u8; n * n];
    let row = |i: usize, r: &mut [u8]| {
        let pi = parents[i];
        for (j, v) in r.iter_mut().enumerate() {
            let pj = parents[j];
            *v = if i == j {
                if has_child[i] {
                    Relation::SelfLoop as u8
                } else {
                    Relation::EndEffector as u8
                }
            } else if pj == i as i64 {
                Relation::Child as u8
            } else if j as i64 == pi {
                Relation::Parent as u8
            } else if pj == pi {
                Relation::Sibling as u8
            } else {
                Relation::NoRelation as u8
            };
        }
    };
    if n >= PAR_MIN_JOINTS {
        out.par_chunks_mut(n).enumerate().for_each(|(i, r)| row(i, r));
    } else {
        out.chunks_mut(n).enumerate().for_each(|(i, r)| row(i, r));
    }
    out
}

/// `J x J` tree hop distances clipped at `d_max` (row-major). `d_max = usize::MAX` gives unclipped distances.
///
/// Row `i`: ancestors of `i` get their depth difference; every other joint `j` is reached through its parent,
/// so `d(i, j) = d(i, parent(j)) + 1` visiting joints parents-first. O(J^2) in all.
pub fn graph_distances(parents: &[i64], d_max: usize) -> Vec<u16> {
    let n = parents.len();
    let order = topological_order(parents);
    let mut out = vec![0u16; n * n];
    let cap = d_max.min(u16::MAX as usize) as u16;
    let row = |i: usize, r: &mut [u16]| {
        let mut is_anc = vec![false; n];
        // unclipped distances in a scratch row; clip at the end
        let mut d = vec![0u32; n];
        let mut a = i;
        let mut k = 0u32;
        loop {
            is_anc[a] = true;
            d[a] = k;
            if parents[a] < 0 {
                break;
            }
            a = parents[a] as usize;
            k += 1;
        }
        for &j in &order[1..] {
            if !is_anc[j] {
                d[j] = d[parents[j] as usize] + 1;
            }
        }
        for (o, v) in r.iter_mut().zip(d) {
            *o = v.min(cap as u32) as u16;
        }
    };
    if n >= PAR_MIN_JOINTS {
        out.par_chunks_mut(n).enumerate().for_each(|(i, r)| row(i, r));
    } else {
        out.chunks_mut(n).enumerate().for_each(|(i, r)| row(i, r));
    }
    out
}

/// Which child continues a kinematic chain: the highest index (`HFirst`, the reference default) or the lowest.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ChainPolicy {
    HFirst,
    LFirst,
}

/// Kinematic chains (`parents2kinchains`): from the root, follow the preferred child; every other child
/// starts a new chain `[j, child, ...]`, visited depth-first in preference order.
pub fn kinematic_chains(parents: &[i64], policy: ChainPolicy) -> Vec<Vec<usize>> {
    let mut ch = children_of(parents);
    for c in ch.iter_mut() {
        if policy == ChainPolicy::HFirst {
            c.reverse();
        }
    }
    let mut chains = Vec::new();
    // stack of (chain start joint or None for the root chain, first joint)
    let mut stack: Vec<(Option<usize>, usize)> = vec![(None, 0)];
    while let Some((start, first)) = stack.pop() {
        let mut chain = Vec::new();
        if let Some(s) = start {
            chain.push(s);
        }
        let mut j = first;
        loop {
            chain.push(j);
            let c = &ch[j];
            if c.is_empty() {
                break;
            }
            for &other in c[1..].iter().rev() {
                stack.push((Some(j), other));
            }
            j = c[0];
        }
        chains.push(chain);
    }
    chains
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn small_tree() {
        // 0 -> 1 -> 2, 0 -> 3
        let p = [-1, 0, 1, 0];
        let r = joint_relations(&p);
        assert_eq!(&r[0..4], &[0, 2, 4, 2]);
        assert_eq!(&r[4..8], &[1, 0, 2, 3]);
        assert_eq!(r[2 * 4 + 2], 5);
        let d = graph_distances(&p, 5);
        assert_eq!(&d[2 * 4..3 * 4], &[2, 1, 0, 3]);
        assert_eq!(graph_distances(&p, 2)[2 * 4 + 3], 2);
        assert_eq!(kinematic_chains(&p, ChainPolicy::HFirst), vec![vec![0, 3], vec![0, 1, 2]]);
        assert_eq!(kinematic_chains(&p, ChainPolicy::LFirst), vec![vec![0, 1, 2], vec![0, 3]]);
    }
}
