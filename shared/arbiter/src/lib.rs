//! The dualpath Arbiter: a lightweight query Transformer that estimates scene complexity,
//! `P_complex` in [0, 1], from Qwen3-VL's multilevel visual features before any language
//! decoding (paper, "Scene Arbiter Module").
//!
//! It owns the network (config, weights layout, random init, forward pass, `save`/`load`
//! of a model folder) and everything needed to fit it: the feature dump format
//! ([`dataset`]), the offline risk cost C_r ([`risk`]), training with the risk-weighted loss
//! ([`train`]), and the choice of the routing threshold tau ([`calibrate`], [`plot`]). The
//! network that is trained is the one the runtime loads: its modules are built over candle
//! `Var`s with differentiable ops. It does not run the vision encoder or the decoders that
//! produce its inputs (the CLI's `dualpath features dump` does, with the pipeline's stages).
//!
//! A model folder holds `config.json` ([`ArbiterConfig`]) and `model.safetensors` (tensor
//! names in [`weights`]). Inputs are M = `num_levels` maps per frame, in the order of
//! `feature_names` (for Qwen3-VL: `embeds`, `deepstack_0`, `deepstack_1`, `deepstack_2`).
//!
//! ```
//! use candle_core::{Device, Tensor};
//! use dualpath_arbiter::{Arbiter, ArbiterConfig, FeatureMaps};
//! let dev = Device::Cpu;
//! let cfg = ArbiterConfig::tiny();
//! let arbiter = Arbiter::init(cfg.clone(), 0, &dev)?;
//! let maps = (0..cfg.num_levels)
//!     .map(|_| Tensor::randn(0f32, 1.0, (16, cfg.feature_dim), &dev))
//!     .collect::<Result<Vec<_>, _>>()?;
//! let p = arbiter.score(&FeatureMaps::new(maps)?)?;
//! assert!((0.0..=1.0).contains(&p));
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

pub mod attention;
pub mod block;
pub mod calibrate;
pub mod config;
pub mod dataset;
pub mod error;
pub mod features;
pub mod layer_norm;
pub mod mlp;
pub mod model;
pub mod plot;
pub mod risk;
pub mod train;
pub mod weights;

/// The tensor library the API is written in (re-exported so callers need no extra dependency).
pub use candle_core;
pub use config::ArbiterConfig;
pub use error::{ArbiterError, Result};
pub use features::FeatureMaps;
pub use model::{Arbiter, CONFIG_FILE, WEIGHTS_FILE};
