//! The byte-level BPE model: merge ranks and the merge loop.

use std::cmp::Reverse;
use std::collections::{BinaryHeap, HashMap};

use crate::bytelevel::bytes_to_unicode;

/// No neighbour in the symbol list.
const NONE: usize = usize::MAX;

/// Merge table over interned symbol strings.
#[derive(Debug)]
pub(crate) struct Bpe {
    /// Interned symbol strings (in byte-level characters).
    symbols: Vec<String>,
    /// Vocabulary id of each interned symbol, if it has one.
    symbol_vocab: Vec<Option<u32>>,
    /// The symbol of each single byte.
    byte_symbol: [u32; 256],
    /// `(left, right)` → `(rank, merged symbol)`.
    merges: HashMap<(u32, u32), (u32, u32)>,
}

/// One symbol of the word being merged: a doubly linked list over the initial byte positions.
#[derive(Clone, Copy)]
struct Sym {
    id: u32,
    prev: usize,
    next: usize,
    alive: bool,
}

impl Bpe {
    /// Builds the table. `merges` are in rank order; a pair listed twice keeps its last rank (as
    /// both Hugging Face implementations do). `vocab` gives the id of every symbol that has one.
    pub(crate) fn new(merges: &[(String, String)], vocab: &HashMap<String, u32>) -> Bpe {
        let mut interner: HashMap<String, u32> = HashMap::new();
        let mut symbols: Vec<String> = Vec::new();
        let mut intern = |s: &str, symbols: &mut Vec<String>| -> u32 {
            if let Some(&id) = interner.get(s) {
                return id;
            }
            let id = symbols.len() as u32;
            symbols.push(s.to_owned());
            interner.insert(s.to_owned(), id);
            id
        };
        let table = bytes_to_unicode();
        let mut byte_symbol = [0u32; 256];
        let mut buf = [0u8; 4];
        for (b, c) in table.iter().enumerate() {
            byte_symbol[b] = intern(c.encode_utf8(&mut buf), &mut symbols);
        }
        let mut map = HashMap::with_capacity(merges.len());
        let mut joined = String::new();
        for (rank, (a, b)) in merges.iter().enumerate() {
            let l = intern(a, &mut symbols);
            let r = intern(b, &mut symbols);
            joined.clear();
            joined.push_str(a);
            joined.push_str(b);
            let m = intern(&joined, &mut symbols);
            map.insert((l, r), (rank as u32, m));
        }
        let symbol_vocab = symbols.iter().map(|s| vocab.get(s).copied()).collect();
        Bpe { symbols, symbol_vocab, byte_symbol, merges: map }
    }

    /// Vocabulary id of an interned symbol.
    pub(crate) fn vocab_id(&self, sym: u32) -> Option<u32> {
        self.symbol_vocab[sym as usize]
    }

    /// The text of an interned symbol.
    #[allow(dead_code)]
    pub(crate) fn symbol(&self, sym: u32) -> &str {
        &self.symbols[sym as usize]
    }

    /// Runs the merge loop of the slow `GPT2Tokenizer.bpe` on the UTF-8 bytes of one pre-token and
    /// appends the resulting symbols to `out`.
    ///
    /// The slow loop repeatedly takes the lowest-ranked adjacent pair and merges all its
    /// non-overlapping occurrences left to right. Here a heap of `(rank, position)` entries with
    /// lazy invalidation finds that pair in O(log n); all entries of that rank are taken out
    /// before any is applied, so pairs created by the sweep wait for the next round exactly as in
    /// the slow loop (which recomputes the pair set only after the sweep). O(n log n) per word.
    pub(crate) fn merge_word(&self, bytes: &[u8], out: &mut Vec<u32>) {
        let n = bytes.len();
        if n <= 1 {
            out.extend(bytes.iter().map(|&b| self.byte_symbol[b as usize]));
            return;
        }
        let mut syms: Vec<Sym> = bytes
            .iter()
            .enumerate()
            .map(|(i, &b)| Sym {
                id: self.byte_symbol[b as usize],
                prev: if i == 0 { NONE } else { i - 1 },
                next: if i + 1 == n { NONE } else { i + 1 },
                alive: true,
            })
            .collect();
        // Entries: (rank, left position, left symbol, right symbol).
        let mut heap: BinaryHeap<Reverse<(u32, usize, u32, u32)>> = BinaryHeap::new();
        for i in 0..n - 1 {
            let (l, r) = (syms[i].id, syms[i + 1].id);
            if let Some(&(rank, _)) = self.merges.get(&(l, r)) {
                heap.push(Reverse((rank, i, l, r)));
            }
        }
        let valid = |syms: &[Sym], pos: usize, l: u32, r: u32| -> bool {
            let s = syms[pos];
            s.alive && s.id == l && s.next != NONE && syms[s.next].id == r
        };
        let mut batch: Vec<(usize, u32, u32)> = Vec::new();
        while let Some(Reverse((rank, pos, l, r))) = heap.pop() {
            if !valid(&syms, pos, l, r) {
                continue;
            }
            batch.clear();
            batch.push((pos, l, r));
            while let Some(&Reverse((next_rank, p, a, b))) = heap.peek() {
                if next_rank != rank {
                    break;
                }
                heap.pop();
                batch.push((p, a, b));
            }
            // The heap yields equal ranks in increasing position: a left-to-right sweep.
            for &(pos, l, r) in &batch {
                if !valid(&syms, pos, l, r) {
                    continue; // overlapped by a merge just made in this sweep
                }
                let merged = self.merges[&(l, r)].1;
                let right = syms[pos].next;
                let after = syms[right].next;
                syms[right].alive = false;
                syms[pos].id = merged;
                syms[pos].next = after;
                if after != NONE {
                    syms[after].prev = pos;
                    if let Some(&(rk, _)) = self.merges.get(&(merged, syms[after].id)) {
                        heap.push(Reverse((rk, pos, merged, syms[after].id)));
                    }
                }
                let before = syms[pos].prev;
                if before != NONE
                    && let Some(&(rk, _)) = self.merges.get(&(syms[before].id, merged))
                {
                    heap.push(Reverse((rk, before, syms[before].id, merged)));
                }
            }
        }
        let mut i = 0;
        while i != NONE {
            out.push(syms[i].id);
            i = syms[i].next;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn toy(merges: &[(&str, &str)]) -> Bpe {
        let merges: Vec<(String, String)> = merges.iter().map(|(a, b)| (a.to_string(), b.to_string())).collect();
        Bpe::new(&merges, &HashMap::new())
    }

    fn run(bpe: &Bpe, word: &str) -> Vec<String> {
        let mut out = Vec::new();
        bpe.merge_word(word.as_bytes(), &mut out);
        out.into_iter().map(|s| bpe.symbol(s).to_owned()).collect()
    }

    #[test]
    fn merges_by_rank_left_to_right() {
        let bpe = toy(&[("a", "a"), ("aa", "a")]);
        assert_eq!(run(&bpe, "aaa"), ["aaa"]);
        assert_eq!(run(&bpe, "aaaa"), ["aa", "aa"]); // all (a,a) first, then (aa,a) has no match
        assert_eq!(run(&bpe, "aaaaa"), ["aa", "aaa"]);
        let bpe = toy(&[("b", "c"), ("a", "b")]);
        assert_eq!(run(&bpe, "abc"), ["a", "bc"]);
        assert_eq!(run(&bpe, "x"), ["x"]);
        assert_eq!(run(&bpe, ""), Vec::<String>::new());
    }

    #[test]
    fn sweep_defers_lower_ranked_new_pairs() {
        // ("ab","a") has a lower rank than ("a","b"), which creates its left part (possible only
        // in a hand-made merge list). The slow loop merges every (a,b) of "abab" first, giving
        // [ab, ab], and (ab,a) never occurs; applying (ab,a) as soon as it appears would give
        // [aba, b].
        let bpe = toy(&[("ab", "a"), ("a", "b")]);
        assert_eq!(run(&bpe, "abab"), ["ab", "ab"]);
        assert_eq!(run(&bpe, "aba"), ["aba"]);
    }
}
