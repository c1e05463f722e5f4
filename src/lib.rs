//! # avblip
//!
//! A pure-Rust CPU engine for AVBLIP (BLIP-2 Q-former + long-context fusion +
//! frozen OPT decoder). This facade re-exports the workspace crates; the
//! `avblip` binary is the command-line front end.

pub use avblip_eval as eval;
pub use avblip_loader as loader;
pub use avblip_model as model;
pub use avblip_tensor as tensor;
pub use avblip_tokenizer as tokenizer;
