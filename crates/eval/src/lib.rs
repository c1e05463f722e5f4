//! avblip-eval
