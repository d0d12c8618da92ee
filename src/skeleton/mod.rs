//! The skeleton: joint names, parents and rest offsets, and everything derived from the hierarchy alone —
//! validation (single root, acyclic), depth-first order, joint relations and graph distances (the
//! topology conditions of the model, `anytop-reference.md` §2.6), kinematic chains (§2.7), joint-name cleanup
//! (§3.8), and the foot and face joints of any rig (by name, by mirrored names, or from the rest pose).

mod names;
mod pose;
mod symmetry;
mod topology;

pub use names::{clean_joint_name, detect_face_joints, foot_joints, mirrored_name_pairs};
pub use pose::{slerp, Animation};
pub use symmetry::{find_face_joints, find_foot_joints, FaceRule, FootRule, FoundFace};
pub use topology::{graph_distances, joint_relations, kinematic_chains, ChainPolicy, Relation};

use crate::error::{Error, Result};
use crate::math::Vec3;

/// The model's maximum joint count (`MAX_JOINTS` of the reference).
pub const MAX_JOINTS: usize = 143;
/// Graph distances are clipped at this many hops (`MAX_PATH_LEN`).
pub const DEFAULT_D_MAX: usize = 5;

/// A joint hierarchy with rest offsets. Joint 0 is the root (`parents[0] == -1`).
#[derive(Clone, Debug, PartialEq)]
pub struct Skeleton {
    pub names: Vec<String>,
    pub parents: Vec<i64>,
    pub offsets: Vec<Vec3>,
}

impl Skeleton {
    pub fn new(names: Vec<String>, parents: Vec<i64>, offsets: Vec<Vec3>) -> Result<Self> {
        if names.len() != parents.len() || names.len() != offsets.len() {
            return Err(Error::invalid(format!("skeleton arrays disagree: {} names, {} parents, {} offsets", names.len(), parents.len(), offsets.len())));
        }
        validate_parents(&parents)?;
        Ok(Skeleton { names, parents, offsets })
    }

    pub fn len(&self) -> usize {
        self.parents.len()
    }
    pub fn is_empty(&self) -> bool {
        self.parents.is_empty()
    }

    pub fn children(&self) -> Vec<Vec<usize>> {
        children_of(&self.parents)
    }

    /// Index of a joint by exact name.
    pub fn index_of(&self, name: &str) -> Option<usize> {
        self.names.iter().position(|n| n == name)
    }
}

/// Children lists, ascending.
pub fn children_of(parents: &[i64]) -> Vec<Vec<usize>> {
    let mut ch = vec![Vec::new(); parents.len()];
    for (j, &p) in parents.iter().enumerate() {
        if p >= 0 {
            ch[p as usize].push(j);
        }
    }
    ch
}

/// Check a parent array: joint 0 is the only root, every parent index is in range, and there is no cycle.
pub fn validate_parents(parents: &[i64]) -> Result<()> {
    let n = parents.len();
    if n == 0 {
        return Err(Error::invalid("skeleton has no joints"));
    }
    let roots: Vec<usize> = (0..n).filter(|&j| parents[j] < 0).collect();
    if roots.len() != 1 {
        return Err(Error::invalid(format!("skeleton must have exactly one root, found {} ({:?})", roots.len(), roots)));
    }
    if roots[0] != 0 {
        return Err(Error::invalid(format!("the root must be joint 0, found joint {}", roots[0])));
    }
    for (j, &p) in parents.iter().enumerate() {
        if p >= n as i64 {
            return Err(Error::invalid(format!("joint {j} has parent {p}, out of range for {n} joints")));
        }
        if p == j as i64 {
            return Err(Error::invalid(format!("joint {j} is its own parent")));
        }
    }
    // Every joint must reach the root in fewer than n steps.
    let mut state = vec![0u8; n]; // 0 unknown, 1 reaches root
    state[0] = 1;
    for start in 0..n {
        let mut path = Vec::new();
        let mut j = start;
        while state[j] == 0 {
            path.push(j);
            if path.len() > n {
                return Err(Error::invalid(format!("cyclic hierarchy: joint {start} never reaches the root")));
            }
            j = parents[j] as usize;
        }
        for p in path {
            state[p] = 1;
        }
    }
    Ok(())
}

/// Depth-first pre-order from the root, children in ascending index order.
pub fn dfs_order(parents: &[i64]) -> Vec<usize> {
    let ch = children_of(parents);
    let mut out = Vec::with_capacity(parents.len());
    let mut stack = vec![0usize];
    while let Some(j) = stack.pop() {
        out.push(j);
        for &c in ch[j].iter().rev() {
            stack.push(c);
        }
    }
    out
}

/// Breadth-first order from the root: every parent comes before its children.
pub fn topological_order(parents: &[i64]) -> Vec<usize> {
    let ch = children_of(parents);
    let mut out = Vec::with_capacity(parents.len());
    out.push(0);
    let mut k = 0;
    while k < out.len() {
        let j = out[k];
        out.extend_from_slice(&ch[j]);
        k += 1;
    }
    out
}

/// `j` and all its descendants.
pub fn subtree(parents: &[i64], j: usize) -> Vec<usize> {
    let ch = children_of(parents);
    let mut out = vec![j];
    let mut k = 0;
    while k < out.len() {
        let x = out[k];
        out.extend_from_slice(&ch[x]);
        k += 1;
    }
    out.sort_unstable();
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rejects_bad_hierarchies() {
        assert!(validate_parents(&[-1, 0, 1]).is_ok());
        let e = validate_parents(&[-1, -1, 1]).unwrap_err().to_string();
        assert!(e.contains("exactly one root"), "{e}");
        let e = validate_parents(&[-1, 2, 1]).unwrap_err().to_string();
        assert!(e.contains("cyclic"), "{e}");
        let e = validate_parents(&[-1, 5]).unwrap_err().to_string();
        assert!(e.contains("out of range"), "{e}");
        let e = validate_parents(&[1, -1]).unwrap_err().to_string();
        assert!(e.contains("root must be joint 0"), "{e}");
    }

    #[test]
    fn orders() {
        let p = [-1, 0, 0, 1, 2, 1];
        assert_eq!(dfs_order(&p), vec![0, 1, 3, 5, 2, 4]);
        assert_eq!(topological_order(&p), vec![0, 1, 2, 3, 5, 4]);
        assert_eq!(subtree(&p, 1), vec![1, 3, 5]);
    }
}
