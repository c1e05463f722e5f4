//! Parity with pycocoevalcap 1.2 (PTBTokenizer jar, BLEU Python scorer, METEOR 1.5 jar) on the
//! committed corpora. Expected values were computed by
//! `weights-tools/avblip_tools/golden_eval.py::write_eval_goldens` and committed as fixtures.
//!
//! METEOR uses `fixtures/meteor-en.subset.v1.gz`, the resources restricted to what the committed
//! corpora can reach (see `avblip_eval::meteor::resources::restrict` for why that cannot change any
//! score). It is regenerated from the full file by the ignored test `make_meteor_subset`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use avblip_eval::meteor::resources::{RawSections, read_maybe_gz, restrict};
use avblip_eval::meteor::{Meteor, MeteorResources};
use avblip_eval::{bleu, ptb, score_corpus, score_tokenized};
use serde_json::Value;

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

fn load(name: &str) -> Value {
    let p = fixtures().join(name);
    serde_json::from_str(&std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))).unwrap()
}

type RefList = Vec<(String, Vec<String>)>;
type HypList = Vec<(String, String)>;

struct Corpus {
    order: Vec<String>,
    refs: BTreeMap<String, Vec<String>>,
    hyps: BTreeMap<String, String>,
}

impl Corpus {
    /// `(id, refs)` and `(id, hyp)` in coco's (file) order.
    fn ordered(&self) -> (RefList, HypList) {
        let r = self.order.iter().map(|k| (k.clone(), self.refs[k].clone())).collect();
        let h = self.order.iter().map(|k| (k.clone(), self.hyps[k].clone())).collect();
        (r, h)
    }
}

fn strs(v: &Value) -> Vec<String> {
    v.as_array().unwrap().iter().map(|s| s.as_str().unwrap().to_string()).collect()
}

fn corpus_from(v: &Value) -> Corpus {
    let order = strs(&v["order"]);
    let refs = order.iter().map(|k| (k.clone(), strs(&v["refs"][k]))).collect();
    let hyps = order.iter().map(|k| (k.clone(), v["hyps"][k].as_str().unwrap().to_string())).collect();
    Corpus { order, refs, hyps }
}

/// (corpus, expected) pairs: the >= 200-set corpus and ARCH_SPEC §5.6.
fn cases() -> Vec<(&'static str, Corpus, Value)> {
    let main = load("corpus.json");
    let exp = load("expected.json");
    let spec = load("spec56.json");
    vec![("corpus", corpus_from(&main), exp), ("spec56", corpus_from(&spec), spec)]
}

fn tokenized(exp: &Value, c: &Corpus) -> (BTreeMap<String, Vec<String>>, BTreeMap<String, String>) {
    let r = c.order.iter().map(|k| (k.clone(), strs(&exp["ptb"]["refs"][k]))).collect();
    let h = c.order.iter().map(|k| (k.clone(), exp["ptb"]["hyps"][k].as_str().unwrap().to_string())).collect();
    (r, h)
}

fn meteor() -> Meteor {
    let res = MeteorResources::load(&fixtures().join("meteor-en.subset.v1.gz")).expect("subset resources");
    Meteor::new(res)
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap()
}

#[test]
fn corpus_is_big_enough() {
    let c = corpus_from(&load("corpus.json"));
    assert!(c.order.len() >= 200);
    assert!(c.refs.values().any(|r| r.len() > 1));
    assert!(c.hyps.values().any(|h| h.is_empty()));
}

#[test]
fn ptb_matches_jar_on_every_caption() {
    let mut bad = Vec::new();
    let mut n = 0;
    for (name, c, exp) in cases() {
        let (tr, th) = tokenized(&exp, &c);
        // coco tokenizes all references as one file and all hypotheses as another
        let raw_refs: Vec<&str> = c.order.iter().flat_map(|k| c.refs[k].iter().map(String::as_str)).collect();
        let want_refs: Vec<&str> = c.order.iter().flat_map(|k| tr[k].iter().map(String::as_str)).collect();
        let raw_hyps: Vec<&str> = c.order.iter().map(|k| c.hyps[k].as_str()).collect();
        let want_hyps: Vec<&str> = c.order.iter().map(|k| th[k].as_str()).collect();
        for (raw, want) in [(raw_refs, want_refs), (raw_hyps, want_hyps)] {
            let got = ptb::ptb_tokenize_batch(&raw);
            for ((r, w), g) in raw.iter().zip(&want).zip(&got) {
                n += 1;
                if g != w {
                    bad.push(format!("{name}: {r:?}\n   jar  {w:?}\n   rust {g:?}"));
                }
            }
        }
    }
    assert!(bad.is_empty(), "{} of {n} captions differ:\n{}", bad.len(), bad.join("\n"));
}

/// The jar's raw output (before coco's filter) on a batch of lines written as one file.
fn check_raw_lines(cases: &Value) -> Vec<String> {
    let inputs: Vec<&str> = cases.as_array().unwrap().iter().map(|c| c["input"].as_str().unwrap()).collect();
    let got = ptb::ptb_lines(&inputs);
    let mut bad = Vec::new();
    for (c, g) in cases.as_array().unwrap().iter().zip(got) {
        let want = c["jar"].as_str().unwrap();
        let g = g.iter().map(|t| t.to_lowercase()).collect::<Vec<_>>().join(" ");
        if g != want {
            bad.push(format!("{:?}\n   jar  {want:?}\n   rust {g:?}", c["input"].as_str().unwrap()));
        }
    }
    bad
}

#[test]
fn ptb_tricky_cases() {
    let bad = check_raw_lines(&load("ptb_cases.json"));
    assert!(bad.is_empty(), "{} tricky lines differ:\n{}", bad.len(), bad.join("\n"));
}

/// 2000 random lines of tricky tokens separated by spaces: all must match the jar. 2000 more with
/// tokens glued together (adversarial): the number of differing lines must not grow (it is the
/// known gap of this port; see the `ptb` module docs).
#[test]
fn ptb_fuzz() {
    let fuzz = load("ptb_fuzz.json");
    let bad = check_raw_lines(&fuzz["spaced"]);
    assert!(bad.is_empty(), "{} spaced fuzz lines differ:\n{}", bad.len(), bad.join("\n"));
    let glued = check_raw_lines(&fuzz["glued"]);
    eprintln!("glued fuzz: {} / 2000 lines differ from the jar", glued.len());
    assert!(
        glued.len() <= GLUED_FUZZ_KNOWN_DIFFS,
        "{} glued lines differ (was {GLUED_FUZZ_KNOWN_DIFFS}):\n{}",
        glued.len(),
        glued.join("\n")
    );
}

/// Current number of glued-fuzz lines where this port differs from the jar.
const GLUED_FUZZ_KNOWN_DIFFS: usize = 140;

#[test]
fn bleu_matches_pycocoevalcap() {
    for (name, c, exp) in cases() {
        let (tr, th) = tokenized(&exp, &c);
        let pairs: Vec<(String, Vec<String>)> = c.order.iter().map(|k| (th[k].clone(), tr[k].clone())).collect();
        let b = bleu::bleu(&pairs);
        for k in 0..4 {
            let want = f(&exp["bleu"]["corpus"][k]);
            assert!(
                (b.corpus[k] - want).abs() <= 1e-9 * want.abs().max(1e-300),
                "{name} BLEU-{} {} vs {want}",
                k + 1,
                b.corpus[k]
            );
            assert_eq!(b.corpus[k], want, "{name} BLEU-{} not bit-identical", k + 1);
        }
        let mut worst: f64 = 0.0;
        for (i, id) in c.order.iter().enumerate() {
            for k in 0..4 {
                let want = f(&exp["bleu"]["segments"][id][k]);
                let got = b.segments[i][k];
                worst = worst.max((got - want).abs());
                assert!(
                    (got - want).abs() <= 1e-9 * want.abs().max(1e-300),
                    "{name}/{id} BLEU-{} {got} vs {want}",
                    k + 1
                );
            }
        }
        eprintln!("{name}: max |segment BLEU - pycocoevalcap| = {worst:e}");
    }
}

#[test]
fn meteor_matches_jar() {
    let m = meteor();
    let mut worst: f64 = 0.0;
    for (name, c, exp) in cases() {
        let (tr, th) = tokenized(&exp, &c);
        let pairs: Vec<(String, Vec<String>)> = c.order.iter().map(|k| (th[k].clone(), tr[k].clone())).collect();
        let r = m.score_corpus(&pairs);
        let mut bad = Vec::new();
        for (i, id) in c.order.iter().enumerate() {
            let want = f(&exp["meteor"]["segments"][id]);
            let d = (r.segments[i] - want).abs();
            worst = worst.max(d);
            if d > 1e-12 {
                let stats = exp["meteor"].get("stats").and_then(|s| s.get(id)).and_then(Value::as_str).unwrap_or("?");
                bad.push(format!(
                    "{name}/{id}: {} vs jar {want}\n   hyp {:?} refs {:?}\n   rust {}\n   jar  {stats}",
                    r.segments[i],
                    th[id],
                    tr[id],
                    r.stats[i].to_jar_string()
                ));
            }
        }
        assert!(bad.is_empty(), "{} segments differ:\n{}", bad.len(), bad.join("\n"));
        let want = f(&exp["meteor"]["final"]);
        assert!((r.score - want).abs() < 1e-12, "{name} METEOR {} vs {want}", r.score);
    }
    eprintln!("max |segment METEOR - jar| = {worst:e}");
    assert!(worst < 1e-12);
}

#[test]
fn meteor_stats_lines_match_jar() {
    let m = meteor();
    let (_, c, exp) = cases().remove(0);
    let (tr, th) = tokenized(&exp, &c);
    let pairs: Vec<(String, Vec<String>)> = c.order.iter().map(|k| (th[k].clone(), tr[k].clone())).collect();
    let r = m.score_corpus(&pairs);
    for (i, id) in c.order.iter().enumerate() {
        assert_eq!(r.stats[i].to_jar_string(), exp["meteor"]["stats"][id].as_str().unwrap(), "{id}");
    }
}

#[test]
fn end_to_end_from_raw_strings() {
    let m = meteor();
    for (name, c, exp) in cases() {
        let (r, h) = c.ordered();
        let rep = score_corpus(&r, &h, Some(&m)).unwrap();
        for k in 0..4 {
            let want = f(&exp["bleu"]["corpus"][k]);
            assert!((rep.bleu[k] - want).abs() <= 1e-9, "{name} BLEU-{} {} vs {want}", k + 1, rep.bleu[k]);
        }
        let want = f(&exp["meteor"]["final"]);
        assert!((rep.meteor.unwrap() - want).abs() <= 1e-4, "{name} METEOR {:?} vs {want}", rep.meteor);
        for id in &c.order {
            let s = &rep.segments[id];
            assert!((s.bleu[1] - f(&exp["bleu"]["segments"][id][1])).abs() <= 1e-9, "{name}/{id} BLEU-2");
            assert!((s.meteor.unwrap() - f(&exp["meteor"]["segments"][id])).abs() <= 1e-4, "{name}/{id} METEOR");
        }
    }
}

#[test]
fn spec56_values() {
    let spec = load("spec56.json");
    let c = corpus_from(&spec);
    let (tr, th) = tokenized(&spec, &c);
    let rep = score_tokenized(tr, th, Some(&meteor()));
    assert_eq!(rep.bleu, [0.6065306596115452, 0.5349097626152762, 0.5249011454180272, 0.5064500821621801]);
    assert!((rep.meteor.unwrap() - 0.38182538731443644).abs() < 1e-15);
    let seg: Vec<f64> = c.order.iter().map(|k| rep.segments[k].meteor.unwrap()).collect();
    let want = [0.49220658795856287, 0.35036496350364965, 0.319191237100613];
    for (g, w) in seg.iter().zip(want) {
        assert!((g - w).abs() < 1e-15, "{g} vs {w}");
    }
}

#[test]
fn stemmer_matches_jar_sample() {
    let st = avblip_eval::meteor::Stemmer::default();
    let text = std::fs::read_to_string(fixtures().join("stems_sample.tsv")).unwrap();
    let mut n = 0;
    for l in text.lines() {
        let (w, s) = l.split_once('\t').unwrap();
        assert_eq!(st.stem(w), s, "{w}");
        n += 1;
    }
    assert!(n > 1000);
}

/// Every normalized line the committed corpora make METEOR see.
fn meteor_lines(m: &Meteor) -> Vec<Vec<String>> {
    let mut lines = Vec::new();
    for (_, c, exp) in cases() {
        let (tr, th) = tokenized(&exp, &c);
        for k in &c.order {
            for s in tr[k].iter().chain([&th[k]]) {
                lines.push(m.normalize(s));
            }
            // raw strings through this crate's PTB port too (end-to-end test)
            for s in c.refs[k].iter().chain([&c.hyps[k]]) {
                lines.push(m.normalize(&ptb::ptb_tokenize(s)));
            }
        }
        let (r, h) = c.ordered();
        let flat: Vec<&str> = r.iter().flat_map(|(_, v)| v.iter().map(String::as_str)).collect();
        let hy: Vec<&str> = h.iter().map(|(_, v)| v.as_str()).collect();
        for s in ptb::ptb_tokenize_batch(&flat).iter().chain(&ptb::ptb_tokenize_batch(&hy)) {
            lines.push(m.normalize(s));
        }
    }
    lines
}

/// Regenerates `fixtures/meteor-en.subset.v1.gz` from the full resource file:
/// `AVBLIP_METEOR_DATA=/path/meteor-en.v1.gz cargo test -p avblip-eval --release -- --ignored make_meteor_subset`
#[test]
#[ignore]
fn make_meteor_subset() {
    let full = MeteorResources::locate(None);
    let raw = RawSections::parse(&read_maybe_gz(&full).unwrap()).unwrap();
    // Normalization only needs the non-breaking prefixes.
    let m = Meteor::new(
        MeteorResources::from_sections(&RawSections { nonbreaking: raw.nonbreaking.clone(), ..Default::default() })
            .unwrap(),
    );
    let sub = restrict(&raw, &meteor_lines(&m)).unwrap();
    let text = sub.to_text();
    let out = std::fs::File::create(fixtures().join("meteor-en.subset.v1.gz")).unwrap();
    let mut gz = flate2::write::GzEncoder::new(out, flate2::Compression::best());
    std::io::Write::write_all(&mut gz, text.as_bytes()).unwrap();
    gz.finish().unwrap();
    eprintln!(
        "subset: {} exceptions, {} synsets, {} paraphrase lines",
        sub.exceptions.len(),
        sub.synsets.len(),
        sub.paraphrase.len()
    );
}

/// The same METEOR checks with the full resource file (if `$AVBLIP_METEOR_DATA` or the default
/// location has it): `cargo test -p avblip-eval --release -- --ignored full_resources`.
#[test]
#[ignore]
fn full_resources_match_jar() {
    let res = MeteorResources::load(&MeteorResources::locate(None)).unwrap();
    let m = Meteor::new(res);
    for (name, c, exp) in cases() {
        let (tr, th) = tokenized(&exp, &c);
        let pairs: Vec<(String, Vec<String>)> = c.order.iter().map(|k| (th[k].clone(), tr[k].clone())).collect();
        let r = m.score_corpus(&pairs);
        let want = f(&exp["meteor"]["final"]);
        assert!((r.score - want).abs() < 1e-12, "{name} METEOR {} vs {want}", r.score);
        for (i, id) in c.order.iter().enumerate() {
            assert!((r.segments[i] - f(&exp["meteor"]["segments"][id])).abs() < 1e-12, "{name}/{id}");
        }
    }
}

/// Optional check against the jar itself on the *raw* (not PTB-tokenized) corpus strings, which
/// exercises METEOR's own `-norm` normalization on punctuation, contractions and unicode. Needs
/// `java`, `$AVBLIP_METEOR_JAR` (the coco `meteor-1.5.jar`, run from its directory so it finds
/// `data/paraphrase-en.gz`) and the full resource file:
/// `AVBLIP_METEOR_JAR=.../meteor-1.5.jar cargo test -p avblip-eval --release -- --ignored jar_raw`
#[test]
#[ignore]
fn jar_raw_strings_match() {
    use std::io::{BufRead, BufReader, Write};
    use std::process::{Command, Stdio};
    let jar = PathBuf::from(std::env::var("AVBLIP_METEOR_JAR").expect("set AVBLIP_METEOR_JAR"));
    let m = Meteor::new(MeteorResources::load(&MeteorResources::locate(None)).unwrap());
    let mut corpora: Vec<(String, Corpus)> = cases().into_iter().map(|(n, c, _)| (n.to_string(), c)).collect();
    // Optional extra corpus (same format as corpus.json), e.g. built from ptb_fuzz.json lines.
    if let Ok(p) = std::env::var("AVBLIP_JAR_CORPUS") {
        let v: Value = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
        corpora.push((p, corpus_from(&v)));
    }
    for (name, c) in corpora {
        let mut child = Command::new("java")
            .args([
                "-jar",
                "-Xmx2G",
                jar.file_name().unwrap().to_str().unwrap(),
                "-",
                "-",
                "-stdio",
                "-l",
                "en",
                "-norm",
            ])
            .current_dir(jar.parent().unwrap())
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .expect("java");
        let mut stdin = child.stdin.take().unwrap();
        let mut stdout = BufReader::new(child.stdout.take().unwrap());
        let mut line = String::new();
        let mut eval = String::from("EVAL");
        let mut pairs = Vec::new();
        for k in &c.order {
            let h = c.hyps[k].replace("|||", "").replace("  ", " ");
            writeln!(stdin, "SCORE ||| {} ||| {}", c.refs[k].join(" ||| "), h).unwrap();
            stdin.flush().unwrap();
            line.clear();
            stdout.read_line(&mut line).unwrap();
            eval.push_str(&format!(" ||| {}", line.trim()));
            pairs.push((c.hyps[k].clone(), c.refs[k].clone()));
        }
        writeln!(stdin, "{eval}").unwrap();
        stdin.flush().unwrap();
        let mut jar_scores = Vec::new();
        for _ in 0..=c.order.len() {
            line.clear();
            stdout.read_line(&mut line).unwrap();
            jar_scores.push(line.trim().parse::<f64>().unwrap());
        }
        drop(stdin);
        let _ = child.kill();
        let _ = child.wait();
        let r = m.score_corpus(&pairs);
        let mut bad = Vec::new();
        for (i, k) in c.order.iter().enumerate() {
            if (r.segments[i] - jar_scores[i]).abs() > 1e-12 {
                bad.push(format!(
                    "{name}/{k}: {} vs jar {} ({:?} / {:?}) rust tokens {:?}",
                    r.segments[i],
                    jar_scores[i],
                    c.hyps[k],
                    c.refs[k],
                    m.normalize(&c.hyps[k])
                ));
            }
        }
        assert!(bad.is_empty(), "{} segments differ:\n{}", bad.len(), bad.join("\n"));
        assert!(
            (r.score - jar_scores[c.order.len()]).abs() < 1e-12,
            "{name} final {} vs {}",
            r.score,
            jar_scores[c.order.len()]
        );
    }
}
