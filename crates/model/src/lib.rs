//! avblip-model
