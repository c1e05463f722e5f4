//! avblip-tokenizer
