//! Reading `{id: [reference strings]}` and `{id: hypothesis}` JSON files **in key order**.
//!
//! coco's Python reads these with `json.load`, whose dicts keep the file's key order, and that
//! order reaches the PTB jar (see [`crate::score_corpus`]); `serde_json::Value` objects are sorted
//! maps, so the files are parsed here with an order-keeping visitor.

use std::fmt;

use serde::de::{self, Deserializer, MapAccess, Visitor};

/// One entry's value: a list of strings or a single string.
#[derive(Debug, Clone, PartialEq)]
pub enum Captions {
    /// `["a", "b"]`
    List(Vec<String>),
    /// `"a"`
    One(String),
}

impl<'de> de::Deserialize<'de> for Captions {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = Captions;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str("a string or a list of strings")
            }
            fn visit_str<E: de::Error>(self, v: &str) -> Result<Captions, E> {
                Ok(Captions::One(v.to_string()))
            }
            fn visit_string<E: de::Error>(self, v: String) -> Result<Captions, E> {
                Ok(Captions::One(v))
            }
            fn visit_seq<A: de::SeqAccess<'de>>(self, mut seq: A) -> Result<Captions, A::Error> {
                let mut v = Vec::new();
                while let Some(s) = seq.next_element::<String>()? {
                    v.push(s);
                }
                Ok(Captions::List(v))
            }
        }
        d.deserialize_any(V)
    }
}

struct Ordered(Vec<(String, Captions)>);

impl<'de> de::Deserialize<'de> for Ordered {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = Ordered;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str("a JSON object mapping ids to captions")
            }
            fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Ordered, A::Error> {
                let mut v: Vec<(String, Captions)> = Vec::new();
                while let Some((k, c)) = map.next_entry::<String, Captions>()? {
                    // A repeated key keeps its first position and the last value (Python dict).
                    match v.iter_mut().find(|(key, _)| *key == k) {
                        Some(slot) => slot.1 = c,
                        None => v.push((k, c)),
                    }
                }
                Ok(Ordered(v))
            }
        }
        d.deserialize_map(V)
    }
}

/// Parse a JSON object `{id: value}` keeping key order; values are strings or lists of strings.
pub fn parse_ordered(text: &str) -> Result<Vec<(String, Captions)>, serde_json::Error> {
    serde_json::from_str::<Ordered>(text).map(|o| o.0)
}

/// `{id: [reference strings]}` (a single string is accepted as a one-reference list).
pub fn parse_refs(text: &str) -> Result<Vec<(String, Vec<String>)>, String> {
    let v = parse_ordered(text).map_err(|e| e.to_string())?;
    v.into_iter()
        .map(|(k, c)| match c {
            Captions::List(l) if l.is_empty() => Err(format!("id {k:?} has no reference")),
            Captions::List(l) => Ok((k, l)),
            Captions::One(s) => Ok((k, vec![s])),
        })
        .collect()
}

/// `{id: hypothesis}` (a one-element list is accepted, as coco's `[{"caption": ...}]` shape).
pub fn parse_hyps(text: &str) -> Result<Vec<(String, String)>, String> {
    let v = parse_ordered(text).map_err(|e| e.to_string())?;
    v.into_iter()
        .map(|(k, c)| match c {
            Captions::One(s) => Ok((k, s)),
            Captions::List(mut l) if l.len() == 1 => Ok((k, l.remove(0))),
            Captions::List(l) => Err(format!("id {k:?}: expected one hypothesis string, got {} strings", l.len())),
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keeps_key_order() {
        let r = parse_refs(r#"{"b": ["x", "y"], "a": "z"}"#).unwrap();
        assert_eq!(r, vec![("b".into(), vec!["x".into(), "y".into()]), ("a".into(), vec!["z".into()])]);
        let h = parse_hyps(r#"{"2": "q", "1": ["p"]}"#).unwrap();
        assert_eq!(h, vec![("2".into(), "q".into()), ("1".into(), "p".into())]);
        assert!(parse_hyps(r#"{"1": 5}"#).is_err());
        assert!(parse_refs(r#"{"1": []}"#).is_err());
    }
}
