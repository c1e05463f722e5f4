//! OPT decoder against Hugging Face transformers, on the tiny seeded
//! checkpoints in tests/fixtures/opt (written by
//! `python -m avblip_tools golden opt`): token-exact greedy and beam outputs,
//! step logits and per-layer hidden states within 1e-4.

mod common;

use avblip_model::OptModel;
use avblip_model::generate::{GenerationConfig, Prefix, generate};
use avblip_tensor::ThreadPool;
use common::{Golden, assert_close, fixture};

const MODELS: &[&str] = &["tiny-preln", "tiny-postln"];

fn load(name: &str) -> (OptModel, Golden) {
    let (model, _ck) = OptModel::from_dir(&fixture(&format!("opt/{name}"))).unwrap_or_else(|e| panic!("{e}"));
    (model, Golden::open(&format!("opt/{name}.golden.safetensors")))
}

fn cfg(max_new: usize, beams: usize) -> GenerationConfig {
    GenerationConfig { max_new_tokens: max_new, num_beams: beams, eos_token_ids: vec![2], ..Default::default() }
}

fn prompts(g: &Golden) -> usize {
    g.usizes("prompts.count")[0]
}

fn run(model: &OptModel, prefix: &Prefix, cfg: &GenerationConfig) -> Vec<u32> {
    let pool = ThreadPool::new(2).unwrap();
    pool.install(|| generate(model, prefix, cfg, false)).unwrap().ids
}

#[test]
fn greedy_ids_and_step_logits_match_hf() {
    for name in MODELS {
        let (model, g) = load(name);
        let cols = g.usizes("logit_cols");
        let pool = ThreadPool::new(2).unwrap();
        for i in 0..prompts(&g) {
            let ids = g.ids(&format!("p{i}.input_ids"));
            let prefix = Prefix::from_ids(&model, &ids).unwrap();
            let out = pool.install(|| generate(&model, &prefix, &cfg(16, 1), true)).unwrap();
            assert_eq!(out.ids, g.ids(&format!("p{i}.greedy.ids")), "{name} p{i} greedy ids");
            let want = g.f32(&format!("p{i}.greedy.logits"));
            let got: Vec<f32> = out.step_logits.iter().flat_map(|row| cols.iter().map(|&c| row[c])).collect();
            let scale = want.iter().fold(1.0f32, |m, v| m.max(v.abs()));
            assert_close(&got, &want, 1e-4 * scale, 1e-4, &format!("{name} p{i} greedy step logits"));
        }
    }
}

#[test]
fn beam_search_ids_match_hf() {
    for name in MODELS {
        let (model, g) = load(name);
        for i in 0..prompts(&g) {
            let prefix = Prefix::from_ids(&model, &g.ids(&format!("p{i}.input_ids"))).unwrap();
            assert_eq!(run(&model, &prefix, &cfg(12, 4)), g.ids(&format!("p{i}.beam4.ids")), "{name} p{i} beam4");
            let lp = GenerationConfig { length_penalty: 0.5, min_new_tokens: 3, ..cfg(12, 4) };
            assert_eq!(run(&model, &prefix, &lp), g.ids(&format!("p{i}.beam4_lp.ids")), "{name} p{i} beam4_lp");
        }
    }
}

#[test]
fn repetition_penalty_and_custom_eos_match_hf() {
    for name in MODELS {
        let (model, g) = load(name);
        let mut ended_with_eos = 0;
        for i in 0..prompts(&g) {
            let prefix = Prefix::from_ids(&model, &g.ids(&format!("p{i}.input_ids"))).unwrap();
            let rep = GenerationConfig { repetition_penalty: 1.3, ..cfg(16, 1) };
            assert_eq!(run(&model, &prefix, &rep), g.ids(&format!("p{i}.greedy_rep.ids")), "{name} p{i} greedy_rep");
            let eos = g.ids(&format!("p{i}.beam4_eos.eos"));
            let beam = GenerationConfig { eos_token_ids: eos.clone(), ..cfg(12, 4) };
            let got = run(&model, &prefix, &beam);
            assert_eq!(got, g.ids(&format!("p{i}.beam4_eos.ids")), "{name} p{i} beam4_eos");
            ended_with_eos += usize::from(got.last() == eos.first());
            let greedy = GenerationConfig { eos_token_ids: eos, ..cfg(16, 1) };
            assert_eq!(run(&model, &prefix, &greedy), g.ids(&format!("p{i}.greedy_eos.ids")), "{name} p{i} greedy_eos");
        }
        // The fixture is only useful if finished hypotheses actually occur.
        assert!(ended_with_eos >= prompts(&g) / 2, "{name}: only {ended_with_eos} beam results end with EOS");
    }
}

#[test]
fn input_embedding_prefixes_match_hf() {
    for name in MODELS {
        let (model, g) = load(name);
        for e in ["e0", "e1"] {
            let prefix = Prefix::from_embeds(g.f32(&format!("{e}.inputs_embeds")), model.embed_dim());
            assert_eq!(run(&model, &prefix, &cfg(8, 1)), g.ids(&format!("{e}.greedy.ids")), "{name} {e} greedy");
            assert_eq!(run(&model, &prefix, &cfg(8, 4)), g.ids(&format!("{e}.beam4.ids")), "{name} {e} beam4");
        }
    }
}

#[test]
fn hidden_states_and_prefill_logits_match_hf() {
    for name in MODELS {
        let (model, g) = load(name);
        let ids = g.ids("p1.input_ids");
        let prefix = Prefix::from_ids(&model, &ids).unwrap();
        let mut cache = model.new_cache(1, ids.len());
        let mut hidden = Vec::new();
        let logits = model.forward(&prefix.embeds, 1, ids.len(), &mut cache, true, Some(&mut hidden)).unwrap();
        let n_layers = model.config.num_hidden_layers;
        assert_eq!(hidden.len(), n_layers + 1);
        for (j, h) in hidden.iter().enumerate() {
            assert_close(h, &g.f32(&format!("p1.hidden.{j}")), 1e-4, 1e-4, &format!("{name} hidden state {j}"));
        }
        let want = g.f32("p1.prefill.logits");
        let scale = want.iter().fold(1.0f32, |m, v| m.max(v.abs()));
        assert_close(&logits, &want, 1e-4 * scale, 1e-4, &format!("{name} prefill logits"));
    }
}

#[test]
fn logits_are_bitwise_identical_at_1_and_2_threads() {
    for name in MODELS {
        let (model, g) = load(name);
        let ids = g.ids("p2.input_ids");
        let prefix = Prefix::from_ids(&model, &ids).unwrap();
        let run = |threads: usize| {
            let pool = ThreadPool::new(threads).unwrap();
            pool.install(|| {
                let mut cache = model.new_cache(1, ids.len());
                model.forward(&prefix.embeds, 1, ids.len(), &mut cache, true, None).unwrap()
            })
        };
        let (a, b) = (run(1), run(2));
        assert!(a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()), "{name}: 1 vs 2 threads differ");
        // And through generation (beam search exercises the batched decode path).
        let generate_at = |threads: usize| {
            let pool = ThreadPool::new(threads).unwrap();
            pool.install(|| generate(&model, &prefix, &cfg(12, 4), false).unwrap())
        };
        let (x, y) = (generate_at(1), generate_at(2));
        assert_eq!(x.ids, y.ids);
        assert_eq!(x.score.map(f32::to_bits), y.score.map(f32::to_bits));
    }
}
