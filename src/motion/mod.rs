//! The motion representation: animations over a skeleton, forward and inverse kinematics, the 13-feature
//! per-joint encoding of the reference (`(F-1, J, 13)`) and its inverse, and per-skeleton statistics.

pub mod cycle;
pub mod feet;
pub mod ik;
pub mod process;
pub mod recover;
pub mod stats;

pub mod retarget;
pub use process::{rest_pose_height, FaceJoints, Placement, RestPose, FEATURE_LEN};
pub use stats::{compute_stats, denormalise_value, normalise_value, Stats, STD_EPS};
