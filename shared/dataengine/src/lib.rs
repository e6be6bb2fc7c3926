//! `dualpath-dataengine`: the automated S-CoT data engine of the paper.
//!
//! It owns reading perception priors ([`input`]), the critical-path corridor
//! filter's road geometry ([`road_frame`]), the engine's scene facts and the complexity labels
//! from the three risk dimensions ([`facts`]), the action-anchored expert
//! annotation behind one trait with a deterministic template expert
//! ([`expert`]) and an OpenAI-compatible chat client ([`openai`]), and the run
//! itself: resumable journal, splits by scene seed and report ([`engine`]), and
//! the audit against the world's ground truth ([`audit`]); and, for training, the
//! dense per-visual-token targets from the world's maps and truth ([`dense`]) and the
//! action-anchored labels over a planner's own decoded facts ([`reanchor`]).
//!
//! It must not write S-CoT logic of its own (parsing, validation, perception
//! items are `dualpath-scot`'s) and must not read the world's ground truth to
//! make an annotation: `world.jsonl` is used only for the audit, the split key,
//! the reference meta-action label and the dense training targets.

pub mod audit;
pub mod baseline;
pub mod dense;
pub mod engine;
pub mod expert;
pub mod facts;
pub mod input;
pub mod openai;
pub mod reanchor;
pub mod road_frame;

pub use audit::Audit;
pub use engine::{run, AnnotateConfig, Report, SplitConfig};
pub use expert::{Expert, TemplateExpert};
pub use facts::{EngineConfig, EngineFacts, Risk};
pub use openai::{ChatClient, ChatConfig, OpenAiExpert, RequestBudget};
