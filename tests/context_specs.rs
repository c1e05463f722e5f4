//! The engine's context-spec grammar and clip selection against the reference
//! parser (`avblip_ref.parse_context_spec` / `ContextSpec.resolve`), case by
//! case: tests/fixtures/specs/specs.json, written by `weights-tools/golden specs`.

mod common;

use avblip_model::context::ContextSpec;
use common::fixture;

#[test]
fn specs_parse_and_select_clips_as_the_reference_does() {
    let path = fixture("specs/specs.json");
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let golden: serde_json::Value = serde_json::from_str(&text).unwrap();
    let cases = golden["cases"].as_array().expect("cases");
    assert!(cases.len() >= 40, "{} cases", cases.len());
    let (mut valid, mut invalid) = (0, 0);
    for case in cases {
        let spec = case["spec"].as_str().unwrap();
        let parsed = ContextSpec::parse(spec);
        if !case["valid"].as_bool().unwrap() {
            let e = parsed.expect_err(&format!("{spec:?}: the reference rejects it ({})", case["error"]));
            assert!(e.to_string().contains(&format!("\"{spec}\"")), "{spec:?}: the error names the spec: {e}");
            invalid += 1;
            continue;
        }
        let s = parsed.unwrap_or_else(|e| panic!("{spec:?}: the reference accepts it, the engine says {e}"));
        assert_eq!(s.key(), case["key"].as_str().unwrap(), "{spec:?}: key");
        assert_eq!(s.is_baseline(), case["baseline"].as_bool().unwrap(), "{spec:?}: baseline");
        assert_eq!(s.to_string(), spec, "{spec:?}: display");
        for c in case["clips"].as_array().unwrap() {
            let (clip, n) = (c["clip"].as_u64().unwrap() as usize, c["num_clips"].as_u64().unwrap() as usize);
            let want: Vec<(usize, i64)> = c["offsets"]
                .as_array()
                .unwrap()
                .iter()
                .map(|o| o.as_i64().unwrap())
                .map(|o| ((clip as i64 + o) as usize, o))
                .collect();
            assert_eq!(s.clips(clip, n), want, "{spec:?}: clips of clip {clip} of {n}");
        }
        valid += 1;
    }
    assert!(valid >= 15 && invalid >= 20, "{valid} valid, {invalid} invalid");
}
