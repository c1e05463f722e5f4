//! avblip facade
