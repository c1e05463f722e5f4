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
    /// Parses a spec.
    pub fn parse(spec: &str) -> Result<Self, SpecError> {
        let err = |why: String| SpecError { spec: spec.to_string(), why };
        let (mut offsets, mut all_before, mut all_after) = (Vec::new(), false, false);
        let mut seen_zero = false;
        for (i, raw) in spec.split(',').enumerate() {
            let item = raw.trim();
            if item.is_empty() {
                return Err(err(format!("item {} is empty", i + 1)));
            }
            if item == "*" {
                if seen_zero {
                    if all_after {
                        return Err(err("more than one * after 0".into()));
                    }
                    all_after = true;
                } else {
                    if all_before || !offsets.is_empty() {
                        return Err(err("* before 0 must come first and only once".into()));
                    }
                    all_before = true;
                }
                continue;
            }
            if all_after {
                return Err(err(format!("`{item}` after a trailing *")));
            }
            let sign_ok = item == "0" || item.starts_with('+') || item.starts_with('-');
            let value: i64 = item.parse().map_err(|_| err(format!("`{item}` is not an offset (0, -N, +N or *)")))?;
            if !sign_ok {
                return Err(err(format!("`{item}`: write non-zero offsets with a sign (+{item})")));
            }
            if value == 0 {
                seen_zero = true;
            }
            if let Some(&last) = offsets.last()
                && value <= last
            {
                return Err(err(format!("offsets must increase, but {value} follows {last}")));
            }
            if all_before && value < 0 {
                return Err(err(format!("`{item}` after a leading * (which already takes every earlier clip)")));
            }
            offsets.push(value);
        }
        if !seen_zero {
            return Err(err("the current clip 0 must be part of the spec".into()));
        }
        Ok(ContextSpec {
            offsets,
            all_before,
            all_after,
            text: spec.split(',').map(str::trim).collect::<Vec<_>>().join(","),
        })
    }

    /// True for the baseline `0`: no context branch.
    pub fn is_baseline(&self) -> bool {
        self.offsets == [0] && !self.all_before && !self.all_after
    }

    /// The clips (and their offsets) for clip `c` of an `n`-clip video, in
    /// order; clips beyond the video's edges are dropped.
    pub fn clips(&self, c: usize, n: usize) -> Vec<(usize, i64)> {
        let c = c as i64;
        let mut out = Vec::new();
        if self.all_before {
            out.extend((0..c).map(|j| (j as usize, j - c)));
        }
        out.extend(self.offsets.iter().filter(|&&o| (0..n as i64).contains(&(c + o))).map(|&o| ((c + o) as usize, o)));
        if self.all_after {
            out.extend((c + 1..n as i64).map(|j| (j as usize, j - c)));
        }
        out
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
        for s in ["-1,0", "-2,-1,0", "*,0", "-1,0,+1", "-2,-1,0,+1,+2", "*,0,*", " -1 , 0 "] {
            ContextSpec::parse(s).unwrap();
        }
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
            ("*,*,0", "only once"),
            ("0,*,+1", "trailing *"),
            ("*,-1,0", "leading *"),
        ] {
            let e = ContextSpec::parse(s).unwrap_err();
            assert!(e.to_string().contains(why), "{s:?}: {e}");
            assert!(e.to_string().contains(&format!("\"{s}\"")), "{s:?}: {e}");
        }
    }
}
