//! avblip-tensor
pub mod quant;
