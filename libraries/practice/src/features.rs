//! The state-based ablation's features: the pose estimate in place of the image features.
//! The encoder service, the in-process experiment and the demo buffer compute them here.

use fastrlap_core::messages::FEATURE_DIM;

/// The pose estimate (position in tens of metres, heading as cosine and sine), zero beyond.
pub fn pose_features(pose: [f32; 3], out: &mut [f32]) {
    assert_eq!(out.len(), FEATURE_DIM, "features are {FEATURE_DIM} floats");
    out.fill(0.0);
    out[..4].copy_from_slice(&[pose[0] / 10.0, pose[1] / 10.0, pose[2].cos(), pose[2].sin()]);
}
