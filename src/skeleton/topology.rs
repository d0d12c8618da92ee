//! Topology conditions: joint relations and clipped graph distances (reference §2.6) and kinematic chains
//! (§2.7).

use super::children_of;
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
const PAR_MIN_JOINTS: usize = 256;

/// `J x J` relation codes, row-major: `rel[i*J + j]` is the relation of `j` w.r.t. `i` —
/// 0 self, 1 `j` is `i`'s parent, 2 `j` is `i`'s child, 3 sibling, 4 none, 5 end effector (diagonal of leaves).
pub fn joint_relations(parents: &[i64]) -> Vec<u8> {
    let n = parents.len();
    let children = children_of(parents);
    let mut out = vec![Relation::NoRelation as u8; n * n];
    // Fill each row from the adjacency lists (in the reference's precedence: self, child, parent, sibling).
    let row = |i: usize, r: &mut [u8]| {
        let p = parents[i];
        if p >= 0 {
            for &s in &children[p as usize] {
                r[s] = Relation::Sibling as u8;
            }
            r[p as usize] = Relation::Parent as u8;
        } else {
            // roots are siblings of each other (parents equal); a validated skeleton has only one
            for (j, &q) in parents.iter().enumerate() {
                if q < 0 {
                    r[j] = Relation::Sibling as u8;
                }
            }
        }
        for &c in &children[i] {
            r[c] = Relation::Child as u8;
        }
        r[i] = if children[i].is_empty() { Relation::EndEffector as u8 } else { Relation::SelfLoop as u8 };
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
/// Rows are built in depth-first order, where every subtree is a contiguous range: a child's row is its
/// parent's row minus one inside the child's subtree and plus one outside. O(J^2) additions in all, then one
/// gather back to joint order with the clip.
pub fn graph_distances(parents: &[i64], d_max: usize) -> Vec<u16> {
    let n = parents.len();
    let order = super::dfs_order(parents);
    let mut pos = vec![0usize; n];
    for (k, &j) in order.iter().enumerate() {
        pos[j] = k;
    }
    // subtree sizes, children after parents in `order`
    let mut size = vec![1usize; n];
    for &j in order.iter().rev() {
        if parents[j] >= 0 {
            size[parents[j] as usize] += size[j];
        }
    }
    // rows in DFS-position space
    let mut rows = vec![0u32; n * n];
    for (k, &j) in order.iter().enumerate().skip(1) {
        let p = parents[j] as usize;
        rows[k] = rows[pos[p]] + 1; // depth, row 0 = the root's distances
    }
    for k in 1..n {
        let j = order[k];
        let pk = pos[parents[j] as usize];
        let (done, rest) = rows.split_at_mut(k * n);
        let parent_row = &done[pk * n..(pk + 1) * n];
        let row = &mut rest[..n];
        let (a, b) = (k, k + size[j]);
        for (x, &v) in row[..a].iter_mut().zip(&parent_row[..a]) {
            *x = v + 1;
        }
        for (x, &v) in row[a..b].iter_mut().zip(&parent_row[a..b]) {
            *x = v - 1;
        }
        for (x, &v) in row[b..].iter_mut().zip(&parent_row[b..]) {
            *x = v + 1;
        }
    }
    let cap = d_max.min(u16::MAX as usize) as u32;
    if order.iter().enumerate().all(|(k, &j)| k == j) {
        // joints already in depth-first order (every BVH): no gather needed
        return rows.into_iter().map(|v| v.min(cap) as u16).collect();
    }
    let mut out = vec![0u16; n * n];
    let gather = |i: usize, r: &mut [u16]| {
        let src = &rows[pos[i] * n..(pos[i] + 1) * n];
        for (j, o) in r.iter_mut().enumerate() {
            *o = src[pos[j]].min(cap) as u16;
        }
    };
    if n >= PAR_MIN_JOINTS * 4 {
        out.par_chunks_mut(n).enumerate().for_each(|(i, r)| gather(i, r));
    } else {
        out.chunks_mut(n).enumerate().for_each(|(i, r)| gather(i, r));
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
