//! avblip-loader
