//! Added (and special) tokens: the split of the input text on them, before BPE.

/// A token matched literally in the input and mapped straight to its id.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct AddedToken {
    /// The literal text.
    pub content: String,
    /// Its id.
    pub id: u32,
    /// Dropped by `decode(.., skip_special_tokens = true)`.
    pub special: bool,
    /// Whitespace to the left of a match is swallowed by it.
    pub lstrip: bool,
    /// Whitespace to the right of a match is swallowed by it.
    pub rstrip: bool,
}

/// A piece of the input after the added-token split.
#[derive(Debug, PartialEq, Eq)]
pub(crate) enum Segment<'a> {
    /// Ordinary text, to be pre-tokenized and BPE-encoded.
    Text(&'a str),
    /// An added token's id.
    Added(u32),
}

#[derive(Debug, Default)]
struct Node {
    children: Vec<(u8, u32)>,
    /// Index into `AddedTrie::tokens` of the token ending here.
    token: Option<u32>,
}

/// Byte trie over the added tokens for a leftmost-longest split (what both the slow
/// tokenizer's `Trie.split` and the `tokenizers` Aho-Corasick matcher do).
#[derive(Debug)]
pub(crate) struct AddedTrie {
    nodes: Vec<Node>,
    tokens: Vec<AddedToken>,
}

impl AddedTrie {
    /// Builds the trie; a later token with the same content replaces an earlier one.
    pub(crate) fn new(tokens: Vec<AddedToken>) -> AddedTrie {
        let mut trie = AddedTrie { nodes: vec![Node::default()], tokens: Vec::new() };
        for tok in tokens {
            if tok.content.is_empty() {
                continue;
            }
            let mut node = 0usize;
            for &b in tok.content.as_bytes() {
                node = match trie.nodes[node].children.iter().find(|(c, _)| *c == b) {
                    Some(&(_, child)) => child as usize,
                    None => {
                        let child = trie.nodes.len();
                        trie.nodes.push(Node::default());
                        trie.nodes[node].children.push((b, child as u32));
                        child
                    }
                };
            }
            match trie.nodes[node].token {
                Some(i) => trie.tokens[i as usize] = tok,
                None => {
                    trie.nodes[node].token = Some(trie.tokens.len() as u32);
                    trie.tokens.push(tok);
                }
            }
        }
        trie
    }

    /// Number of added tokens.
    pub(crate) fn len(&self) -> usize {
        self.tokens.len()
    }

    /// The longest added token that starts at `text[at..]`, as (token index, length in bytes).
    fn longest_at(&self, text: &[u8], at: usize) -> Option<(usize, usize)> {
        let mut node = 0usize;
        let mut best = None;
        for (k, &b) in text[at..].iter().enumerate() {
            match self.nodes[node].children.iter().find(|(c, _)| *c == b) {
                Some(&(_, child)) => node = child as usize,
                None => break,
            }
            if let Some(t) = self.nodes[node].token {
                best = Some((t as usize, k + 1));
            }
        }
        best
    }

    /// Splits `text` into ordinary text and added tokens, leftmost-longest. Empty text segments
    /// are left out.
    pub(crate) fn split<'a>(&self, text: &'a str) -> Vec<Segment<'a>> {
        let mut out = Vec::new();
        if self.tokens.is_empty() {
            if !text.is_empty() {
                out.push(Segment::Text(text));
            }
            return out;
        }
        let bytes = text.as_bytes();
        let mut start = 0; // start of the pending ordinary text
        let mut i = 0;
        while i < bytes.len() {
            // Tokens are valid UTF-8, so a match can only begin on a char boundary.
            let Some((t, len)) = self.longest_at(bytes, i) else {
                i += 1;
                continue;
            };
            let tok = &self.tokens[t];
            let mut text_end = i;
            if tok.lstrip {
                text_end = start + text[start..i].trim_end().len();
            }
            if start < text_end {
                out.push(Segment::Text(&text[start..text_end]));
            }
            out.push(Segment::Added(tok.id));
            i += len;
            if tok.rstrip {
                i = text.len() - text[i..].trim_start().len();
            }
            start = i;
        }
        if start < text.len() {
            out.push(Segment::Text(&text[start..]));
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tok(content: &str, id: u32) -> AddedToken {
        AddedToken { content: content.into(), id, special: true, lstrip: false, rstrip: false }
    }

    #[test]
    fn leftmost_longest() {
        let trie = AddedTrie::new(vec![tok("</s>", 2), tok("<pad>", 1), tok("</s></s>", 9), tok("<", 7)]);
        use Segment::*;
        assert_eq!(trie.split("a</s>b"), [Text("a"), Added(2), Text("b")]);
        assert_eq!(trie.split("</s></s></s>"), [Added(9), Added(2)]);
        assert_eq!(trie.split("x<y"), [Text("x"), Added(7), Text("y")]);
        assert_eq!(trie.split("</x"), [Added(7), Text("/x")]);
        assert_eq!(trie.split(""), []);
        assert_eq!(trie.split("日本</s>"), [Text("日本"), Added(2)]);
    }

    #[test]
    fn strip_flags() {
        let mut t = tok("<m>", 5);
        t.lstrip = true;
        t.rstrip = true;
        let trie = AddedTrie::new(vec![t]);
        use Segment::*;
        assert_eq!(trie.split("a  <m>  b"), [Text("a"), Added(5), Text("b")]);
        assert_eq!(trie.split("  <m>"), [Added(5)]);
    }
}
