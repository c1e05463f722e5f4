//! Parsing generated action sequences into robot micro-steps
//! (`pick fish, place fish on paper towel` → two steps), built from the 12
//! primitives of the paper.

use serde::Serialize;

/// The paper's primitives.
pub const PRIMITIVES: [&str; 12] =
    ["Open", "Close", "Pick", "Place", "Pour", "Stir", "TurnOn", "TurnOff", "Wipe", "Cut", "Scoop", "Squeeze"];

/// Prepositions that separate the object from the place.
const PREPOSITIONS: &[&str] = &[
    "on", "onto", "in", "into", "inside", "to", "from", "with", "under", "over", "at", "off", "above", "beside", "next",
];

/// One micro-step.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct Step {
    /// The primitive, canonically spelled (`TurnOn`), or the word as generated when unknown.
    pub action: String,
    /// What is acted on.
    pub object: String,
    /// `on`, `into`, … when there is a place.
    pub preposition: Option<String>,
    /// Where.
    pub place: Option<String>,
    /// True when `action` is one of the 12 primitives.
    pub known: bool,
}

/// Splits `text` on commas (and `;`, ` then `) into steps.
pub fn parse_actions(text: &str) -> Vec<Step> {
    text.split([',', ';', '\n'])
        .flat_map(|s| s.split(" then "))
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(parse_step)
        .collect()
}

fn parse_step(s: &str) -> Step {
    let words: Vec<&str> = s.split_whitespace().collect();
    // "turn on stove" / "turnon stove" / "TurnOn stove".
    let (action, rest) = match words.as_slice() {
        [a, b, rest @ ..]
            if a.eq_ignore_ascii_case("turn") && (b.eq_ignore_ascii_case("on") || b.eq_ignore_ascii_case("off")) =>
        {
            (format!("turn{b}"), rest)
        }
        [a, rest @ ..] => (a.to_string(), rest),
        [] => (String::new(), &[][..]),
    };
    let canon = PRIMITIVES.iter().find(|p| p.eq_ignore_ascii_case(&action.replace(['_', '-'], "")));
    let split = rest.iter().position(|w| PREPOSITIONS.contains(&w.to_ascii_lowercase().as_str()));
    let (object, preposition, place) = match split {
        Some(i) if i + 1 < rest.len() => {
            (rest[..i].join(" "), Some(rest[i].to_string()), Some(rest[i + 1..].join(" ")))
        }
        _ => (rest.join(" "), None, None),
    };
    Step { action: canon.map_or(action, |p| p.to_string()), object, preposition, place, known: canon.is_some() }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_the_paper_example() {
        let steps = parse_actions("pick fish, place fish on paper towel");
        assert_eq!(steps.len(), 2);
        assert_eq!(
            steps[0],
            Step { action: "Pick".into(), object: "fish".into(), preposition: None, place: None, known: true }
        );
        assert_eq!(steps[1].action, "Place");
        assert_eq!(steps[1].place.as_deref(), Some("paper towel"));
        assert_eq!(steps[1].preposition.as_deref(), Some("on"));
    }

    #[test]
    fn two_word_primitives_and_unknown_actions() {
        let steps = parse_actions("turn on stove, TurnOff burner, juggle eggs");
        assert_eq!(steps[0].action, "TurnOn");
        assert_eq!(steps[0].object, "stove");
        assert_eq!(steps[1].action, "TurnOff");
        assert!(!steps[2].known);
        assert_eq!(steps[2].action, "juggle");
    }
}
