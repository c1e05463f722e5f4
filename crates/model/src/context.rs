//! Context specs as written in the paper's tables: `0`, `-1,0`, `-2,-1,0`,
//! `*,0`, `-1,0,+1`, `-2,-1,0,+1,+2`, `*,0,*` (docs/avblip-format.md).

use std::fmt;

/// Which neighbouring clips the long-context Q-former reads.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ContextSpec {
    /// Explicit offsets, strictly increasing, containing 0.
    offsets: Vec<i64>,
    /// `*` before 0: every earlier clip.
    all_before: bool,
    /// `*` after 0: every later clip.
    all_after: bool,
    text: String,
}

/// Why a context spec does not parse.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("invalid context spec \"{spec}\": {why} (examples: 0, -1,0, -2,-1,0, *,0, -1,0,+1, -2,-1,0,+1,+2, *,0,*)")]
pub struct SpecError {
    /// The spec as given.
    pub spec: String,
    /// What is wrong.
    pub why: String,
}

impl ContextSpec {
    /// Parses a spec, with the reference's grammar (`avblip_ref.parse_context_spec`,
    /// checked against it by `tests/context_specs.rs`): comma-separated items, no
    /// whitespace; an item is `0`, `-N` or `+N` (N ≥ 1, no leading zero, sign
    /// required) or `*`; a `*` counts as −∞ before the `0` and +∞ after it, and
    /// the items must strictly increase, so a `*` is the first or the last item
    /// and there is at most one per side. Explicit offsets on a `*` side are
    /// redundant but allowed (`*,-1,0` selects what `*,0` does).
    pub fn parse(spec: &str) -> Result<Self, SpecError> {
        let err = |why: String| SpecError { spec: spec.to_string(), why };
        if spec.is_empty() {
            return Err(err("the spec is empty".into()));
        }
        // `None` is a `*`.
        let mut items: Vec<Option<i64>> = Vec::new();
        for (i, item) in spec.split(',').enumerate() {
            if item.is_empty() {
                return Err(err(format!("item {} is empty", i + 1)));
            }
            if item == "*" {
                items.push(None);
                continue;
            }
            if item.chars().any(char::is_whitespace) {
                return Err(err(format!("`{item}`: no spaces inside a spec")));
            }
            let digits = item.strip_prefix(['+', '-']);
            let well_formed = item == "0"
                || digits
                    .is_some_and(|d| !d.is_empty() && !d.starts_with('0') && d.bytes().all(|b| b.is_ascii_digit()));
            if !well_formed {
                if item.bytes().all(|b| b.is_ascii_digit()) && !item.starts_with('0') {
                    return Err(err(format!("`{item}`: write non-zero offsets with a sign (+{item})")));
                }
                return Err(err(format!(
                    "`{item}` is not an offset (0, -N or +N with N >= 1 and no leading zero, or *)"
                )));
            }
            let value: i64 = item.parse().map_err(|_| err(format!("`{item}` is too large")))?;
            items.push(Some(value));
        }
        let Some(zero) = items.iter().position(|&v| v == Some(0)) else {
            return Err(err("the current clip 0 must be part of the spec".into()));
        };
        // A `*` sorts as -inf before the 0 and +inf after it; items must strictly increase.
        let rank = |i: usize| match items[i] {
            Some(v) => v as f64,
            None if i < zero => f64::NEG_INFINITY,
            None => f64::INFINITY,
        };
        for i in 1..items.len() {
            if rank(i - 1) >= rank(i) {
                return Err(err(match (items[i - 1], items[i]) {
                    (Some(a), Some(b)) => format!("offsets must increase, but {b} follows {a}"),
                    _ => "a * must be the first item (every earlier clip) or the last (every later clip), \
                          at most once per side"
                        .into(),
                }));
            }
        }
        Ok(ContextSpec {
            offsets: items.iter().flatten().copied().collect(),
            all_before: items[0].is_none() && zero > 0,
            all_after: items[items.len() - 1].is_none() && zero < items.len() - 1,
            text: spec.to_string(),
        })
    }

    /// True for the baseline `0`: no context branch.
    pub fn is_baseline(&self) -> bool {
        self.offsets == [0] && !self.all_before && !self.all_after
    }

    /// The clips (and their offsets) for clip `c` of an `n`-clip video, in
    /// order; clips beyond the video's edges are dropped.
    pub fn clips(&self, c: usize, n: usize) -> Vec<(usize, i64)> {
        let (c, n) = (c as i64, n as i64);
        let mut offsets: Vec<i64> = self.offsets.iter().copied().filter(|&o| (0..n).contains(&(c + o))).collect();
        if self.all_before {
            offsets.extend(-c..0);
        }
        if self.all_after {
            offsets.extend(1..n - c);
        }
        // Explicit offsets on a `*` side select clips the `*` already has.
        offsets.sort_unstable();
        offsets.dedup();
        offsets.into_iter().map(|o| ((c + o) as usize, o)).collect()
    }

    /// A filename-safe key (`-2,-1,0,+1,+2` → `m2_m1_0_p1_p2`, `*,0,*` → `s_0_s`).
    pub fn key(&self) -> String {
        self.text
            .split(',')
            .map(|t| t.replace('*', "s").replace('-', "m").replace('+', "p"))
            .collect::<Vec<_>>()
            .join("_")
    }
}

impl fmt::Display for ContextSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.text)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_specs_parse_and_select_clips() {
        let s = ContextSpec::parse("-2,-1,0,+1,+2").unwrap();
        assert_eq!(s.clips(0, 3), vec![(0, 0), (1, 1), (2, 2)]);
        assert_eq!(s.clips(3, 7), vec![(1, -2), (2, -1), (3, 0), (4, 1), (5, 2)]);
        assert_eq!(ContextSpec::parse("*,0").unwrap().clips(2, 5), vec![(0, -2), (1, -1), (2, 0)]);
        assert_eq!(ContextSpec::parse("*,0,*").unwrap().clips(1, 3), vec![(0, -1), (1, 0), (2, 1)]);
        assert!(ContextSpec::parse("0").unwrap().is_baseline());
        assert_eq!(ContextSpec::parse("-1,0,+1").unwrap().key(), "m1_0_p1");
        assert_eq!(ContextSpec::parse("*,0,*").unwrap().key(), "s_0_s");
        for s in ["-1,0", "-2,-1,0", "*,0", "-1,0,+1", "-2,-1,0,+1,+2", "*,0,*"] {
            ContextSpec::parse(s).unwrap();
        }
        // Redundant offsets on a `*` side: the same clips as without them.
        assert_eq!(ContextSpec::parse("*,-1,0").unwrap().clips(2, 5), ContextSpec::parse("*,0").unwrap().clips(2, 5));
    }

    #[test]
    fn bad_specs_say_why() {
        for (s, why) in [
            ("", "empty"),
            ("-1", "current clip 0"),
            ("0,-1", "must increase"),
            ("-1,,0", "empty"),
            ("1,0", "with a sign"),
            ("+1,0", "increase"),
            ("0,1", "with a sign"),
            ("0,x", "not an offset"),
            ("*,*,0", "at most once per side"),
            ("0,*,+1", "the last"),
            ("-1, 0", "no spaces"),
            ("+01,0", "leading zero"),
            ("-0,0", "not an offset"),
        ] {
            let e = ContextSpec::parse(s).unwrap_err();
            assert!(e.to_string().contains(why), "{s:?}: {e}");
            assert!(e.to_string().contains(&format!("\"{s}\"")), "{s:?}: {e}");
        }
    }
}
