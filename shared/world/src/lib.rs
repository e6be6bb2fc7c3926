//! `dualpath-world`: the project's own synthetic driving world.
//!
//! It owns scene generation from a seed ([`scene`]), the road geometry
//! ([`road`]), the dynamics and the IDM+MOBIL expert with the reference
//! meta-action thresholds ([`sim`]), the front camera and software rasteriser
//! that give the image, instance masks, depth and boxes ([`render`]), the
//! ground-truth facts in the S-CoT vocabulary ([`facts`]) and the dataset
//! folder format ([`dataset`]).
//!
//! It must not touch annotation, labels or the S-CoT text format: the data
//! engine (`dualpath-dataengine`) reads what this crate writes as if it came
//! from real perception models and a real log, and `dualpath-scot` alone knows
//! the S-CoT format and rules.

pub mod dataset;
pub mod facts;
pub mod render;
pub mod road;
pub mod scene;
pub mod sim;

pub use dataset::{generate_clip, DatasetWriter, GenConfig, GeneratedFrame, Priors, SceneLine, WorldLine};
pub use render::{render, Camera, Frame};
pub use scene::{generate, Preset, Scene};
pub use sim::{reference_action, rollout, ActionThresholds, ExpertConfig, ExpertState, Rollout};
