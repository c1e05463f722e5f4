//! # avblip-model
//!
//! The models of avblip, one file per component, each mirroring the Hugging
//! Face module it reimplements so tensor names match the state dict:
//!
//! * [`opt`]: the OPT decoder (`OPTForCausalLM`) with a preallocated KV cache;
//! * [`generate`]: greedy and beam search with HF `generate` semantics;
//! * [`qformer`]: the BLIP-2 Q-former (`Blip2QFormerModel`);
//! * [`fusion`]: the long-context fusion encoder;
//! * [`avblip`]: the AVBLIP planner model (multimodal input, long context,
//!   text conditioning), with [`features`] and [`context`] specs;
//! * [`blip2`]: BLIP-2 checkpoints driven by precomputed vision features;
//! * [`actions`]: parsing generated action sequences into micro-steps;
//! * [`nn`]: Linear and LayerNorm.

pub mod actions;
pub mod avblip;
pub mod blip2;
pub mod context;
pub mod features;
pub mod fusion;
pub mod generate;
pub mod nn;
pub mod opt;
pub mod qformer;

pub use generate::{GenerateOutput, GenerationConfig, Prefix};
pub use opt::{KvCache, OptConfig, OptModel};

use avblip_loader::LoadError;

/// Errors from building or running a model.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// Loading weights or configs failed.
    #[error(transparent)]
    Load(#[from] LoadError),
    /// An input does not fit the model.
    #[error("{0}")]
    Input(String),
    /// The prefix plus the tokens to generate exceed the model's positions.
    #[error("{positions} positions requested (prompt + new tokens), but the model has only {max} positions")]
    TooLong {
        /// Positions asked for.
        positions: usize,
        /// Positions available.
        max: usize,
    },
    /// The model produced NaN or infinite logits.
    #[error("the model produced non-finite logits at generation step {step}: check the weights and inputs for NaN/inf")]
    NonFinite {
        /// 0-based generation step.
        step: usize,
    },
}
