//! The 46 GPT-2 tokenizer vectors of llama.cpp (`ggml-vocab-gpt-2.gguf.{inp,out}`, MIT).

mod common;

use avblip_tokenizer::Tokenizer;

/// Reads the cases the way llama.cpp's `tests/test-tokenizer-0.cpp` does: the input file is split
/// on `"\n__ggml_vocab_test__\n"` (each case is written as `text + sep`, so the piece after the
/// last separator is empty and dropped); the output file has one line of space-separated ids per
/// case, surrounded by spaces.
fn read_cases() -> Vec<(String, Vec<u32>)> {
    let dir = common::fixtures().join("llama.cpp");
    let inp = std::fs::read_to_string(dir.join("ggml-vocab-gpt-2.gguf.inp")).unwrap();
    let out = std::fs::read_to_string(dir.join("ggml-vocab-gpt-2.gguf.out")).unwrap();
    const SEP: &str = "\n__ggml_vocab_test__\n";
    let mut texts = Vec::new();
    let mut pos = 0;
    while pos < inp.len() {
        match inp[pos..].find(SEP) {
            Some(k) => {
                texts.push(inp[pos..pos + k].to_owned());
                pos += k + SEP.len();
            }
            None => {
                texts.push(inp[pos..].to_owned());
                break;
            }
        }
    }
    let ids: Vec<Vec<u32>> = out.lines().map(|l| l.split_whitespace().map(|t| t.parse().unwrap()).collect()).collect();
    assert_eq!(texts.len(), ids.len(), "inp and out disagree on the number of cases");
    texts.into_iter().zip(ids).collect()
}

fn gpt2() -> Tokenizer {
    let dir = common::fixtures().join("gpt2");
    Tokenizer::from_vocab_merges(&dir.join("vocab.json"), &dir.join("merges.txt")).unwrap()
}

#[test]
fn all_46_vectors_encode_exactly() {
    let cases = read_cases();
    assert_eq!(cases.len(), 46);
    let tok = gpt2();
    let mut failures = Vec::new();
    for (text, want) in &cases {
        let got = tok.encode_plain(text);
        if &got != want {
            failures.push(format!("{text:?}:\n  want {want:?}\n  got  {got:?}"));
        }
        // Plain GPT-2 adds no BOS.
        assert_eq!(&tok.encode(text), &got);
    }
    assert!(failures.is_empty(), "{} of 46 differ:\n{}", failures.len(), failures.join("\n"));
}

#[test]
fn all_46_vectors_round_trip() {
    let tok = gpt2();
    for (text, ids) in read_cases() {
        assert_eq!(tok.decode(&ids, false), text);
        assert_eq!(tok.decode(&ids, true), text);
    }
}

#[test]
fn gpt2_defaults() {
    let tok = gpt2();
    assert_eq!(tok.vocab_size(), 50257);
    assert_eq!(tok.bos_token_id(), Some(50256));
    assert_eq!(tok.eos_token_id(), Some(50256));
    assert_eq!(tok.pad_token_id(), None);
    assert!(!tok.adds_bos());
    assert_eq!(tok.token_to_id("<|endoftext|>"), Some(50256));
    assert_eq!(tok.id_to_token(15496), Some("Hello"));
    assert_eq!(tok.encode("a<|endoftext|>b"), [64, 50256, 65]);
    assert_eq!(tok.decode(&[64, 50256, 65], true), "ab");
}
