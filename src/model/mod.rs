//! The SSR network, stage by stage, named as the paper and the spec name them.

pub mod backbone;
pub mod bev_encoder;
pub mod future_predictor;
pub mod geometry;
pub mod keys;
pub mod planning_head;
pub mod scene_state;
