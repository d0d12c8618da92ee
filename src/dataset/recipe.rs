//! Data recipes: per-skeleton preprocessing settings (rest-pose file, face joints, foot joints, files to
//! leave out) kept in `data-recipes/*.json`, so a corpus preprocesses without hand-editing code.

use crate::error::{Error, Result};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

/// Settings for one skeleton. Every field is optional; missing ones fall back to the automatic rules.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SkeletonRecipe {
    /// File name (within the skeleton's files) of the rest pose.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rest_pose: Option<String>,
    /// `[right hip, left hip, right shoulder, left shoulder]` joint names.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub face_joints: Option<[String; 4]>,
    /// Joints (names) whose subtrees are foot-contact candidates, replacing the name rule.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub foot_joints: Option<Vec<String>>,
    /// File names to skip.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub exclude: Vec<String>,
    /// Leave the whole skeleton out, for this reason (reported as a warning).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub skip: Option<String>,
}

/// A recipe file: a description and settings per skeleton name (`"*"` applies to all others).
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Recipe {
    #[serde(default)]
    pub description: String,
    /// How to obtain the data (shown to the user; informational).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub source: Option<String>,
    /// Layout hint: `folder-per-skeleton`, `rig-prefix` (`<rig>__<clip>.bvh`) or `single`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub layout: Option<String>,
    #[serde(default)]
    pub skeletons: BTreeMap<String, SkeletonRecipe>,
}

impl Recipe {
    pub fn load(path: &Path) -> Result<Recipe> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        serde_json::from_str(&text).map_err(|e| Error::codec(path, "invalid recipe", e))
    }

    /// Settings for `skeleton`: its own entry, else the `"*"` entry, else defaults.
    pub fn for_skeleton(&self, skeleton: &str) -> SkeletonRecipe {
        self.skeletons.get(skeleton).or_else(|| self.skeletons.get("*")).cloned().unwrap_or_default()
    }
}
