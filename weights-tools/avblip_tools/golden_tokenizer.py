"""Golden outputs for the Rust tokenizer (`crates/tokenizer`).

`write_tokenizer_goldens(out_dir)` builds the OPT tokenizer with transformers from the local
`weights-tools/data/opt-bpe/{vocab.json,merges.txt}` (no hub access), saves it twice and writes the
reference encodings:

* `out_dir/opt-slow/`: `vocab.json` + `merges.txt` + `tokenizer_config.json` +
  `special_tokens_map.json`, laid out like the `facebook/opt-*` hub repositories
  (ARCH_SPEC §3.1);
* `out_dir/opt-fast/`: what transformers' `save_pretrained` writes (`tokenizer.json` +
  `tokenizer_config.json`);
* `out_dir/cases.json`: `{"generator", "transformers", "tokenizers", "cases": [...],
  "gpt2_cases": [...], "prefix_space_cases": [...], "decode_cases": [...]}`; each case is
  `{"text", "ids", "ids_plain", "decoded", "decoded_with_special"}` (`prefix_space_cases`: the
  OPT tokenizer with `add_prefix_space=True`, ids only; `decode_cases`: `{"ids", "decoded",
  "decoded_with_special"}` for id sequences that need not come from any text); `"added_tokens"`:
  OPT with three tokens added past the vocabulary (see `_added_tokens_section`);
* `out_dir/unicode-classes.json`: the letter / number / whitespace classes of the pre-tokenizer
  regex for every code point, as `tokenizers` applies them (see `unicode_classes`).

Every case is checked three ways before it is written: the tokenizer loaded from `opt-slow/`, the one
loaded from `opt-fast/`, and a line-by-line Python port of the slow `GPT2Tokenizer` of transformers 4.x
(the `regex` module pattern, `bytes_to_unicode`, the rank-ordered merge loop, the added-token split)
must give the same ids and the same decoded text. transformers 5 no longer ships a slow GPT-2
tokenizer, hence the port.

The GPT-2 section (`gpt2_cases`, no BOS) uses `out_dir/gpt2/{vocab.json,merges.txt}` (the OpenAI
GPT-2 files, committed with the Rust tests; copied there from the repository's fixtures when
`out_dir` is elsewhere).
"""

from __future__ import annotations

import json
import pathlib
import shutil

GENERATOR = "weights-tools/avblip_tools/golden_tokenizer.py"

_SHARED_OPT = pathlib.Path("/work/shared/data/opt-bpe-rebuilt")
_SHARED_GPT2 = pathlib.Path("/work/shared/data/gpt2-bpe")

# facebook/opt-125m tokenizer_config.json (ARCH_SPEC §3.1), AddedToken objects spelled out.
_OPT_ADDED = {"single_word": False, "lstrip": False, "rstrip": False, "normalized": True, "__type": "AddedToken"}
OPT_TOKENIZER_CONFIG = {
    "errors": "replace",
    "unk_token": {"content": "</s>", **_OPT_ADDED},
    "bos_token": {"content": "</s>", **_OPT_ADDED},
    "eos_token": {"content": "</s>", **_OPT_ADDED},
    "add_prefix_space": False,
    "pad_token": {"content": "<pad>", **_OPT_ADDED},
    "add_bos_token": True,
    "tokenizer_class": "GPT2Tokenizer",
}
OPT_SPECIAL_TOKENS_MAP = {
    "bos_token": {"content": "</s>", "lstrip": False, "normalized": True, "rstrip": False, "single_word": False},
    "eos_token": {"content": "</s>", "lstrip": False, "normalized": True, "rstrip": False, "single_word": False},
    "unk_token": {"content": "</s>", "lstrip": False, "normalized": True, "rstrip": False, "single_word": False},
    "pad_token": {"content": "<pad>", "lstrip": False, "normalized": True, "rstrip": False, "single_word": False},
}


# --------------------------------------------------------------------------------------------
# The corpus
# --------------------------------------------------------------------------------------------


def corpus() -> list[str]:
    """The texts encoded for the goldens (deterministic, no duplicates)."""
    robot = [
        "pick fish, place fish on paper towel",
        "pick fish, place fish on towel\n",
        "Okay, I'll pick up the knife.",
        "I'll place the cup  on 2 plates.",
        "  leading spaces",
        "trailing spaces   ",
        "cut the tomato into 4 slices",
        "Pour 250ml of milk into the bowl, then whisk for 30 seconds.",
        "add salt and pepper to taste",
        "grab the spatula; flip the pancake!",
        "Is the onion chopped? Yes, it is.",
        "The robot moves its left arm to (x=0.35, y=-1.2).",
        "open the fridge door, take out 3 eggs",
        "crack egg into pan -> stir -> serve",
        "Step 1: wash hands. Step 2: dry hands.",
        "pick up knife\nslice bread\nplace bread on plate\n",
        "Confirm: should I put the lid on the pot?",
        "No. Put the lid on the PAN.",
        "heat oil (about 2 tbsp) in a skillet over medium-high heat",
        "stir-fry the vegetables for 5-7 minutes",
        "sprinkle parsley on top.",
        "ROBOT: DONE.",
        "human: thanks!  robot: you're welcome.",
        "put the fish on the paper towel and pat it dry",
        "remove the fish's bones",
        "The chef's knife isn't sharp; it's dull.",
        "What's next? We'd better hurry, they'll arrive soon.",
        "I've finished. I'm ready. You're next. They've left. He'd go. She'll stay.",
        "IT'S DONE, THEY'LL SEE, WE'VE WON, I'M HERE, YOU'RE LATE, HE'D GO, I'D",
        "It'S the fish'S tail, we'LL see, they'Ve, I'M, you'Re, she'D",
        "don't can't won't shouldn't",
        "'s 't 're 've 'm 'll 'd",
        "'sup 'till 'dark 'mm 'rest 'veg",
        "rock 'n' roll",
        "''quoted'' and \"double\" and `back`",
        "a'b'c'd",
        "1'2'3",
        "y'all",
    ]
    whitespace = [
        "",
        " ",
        "  ",
        "   ",
        "\t",
        "\t\t",
        "\n",
        "\n\n",
        "\n\n\n",
        "\r\n",
        "line1\r\nline2\r\n",
        "a\r\n\r\nb",
        " \n",
        "\n ",
        "a \nb",
        "a\n b",
        "a\t b",
        "a \tb",
        "a  \t  b",
        "tab\tseparated\tvalues",
        "\tindented",
        "    four-space indent",
        "word    word",
        "end with newline\n",
        "end with spaces and newline  \n",
        " leading and trailing ",
        "x \u00a0y",
        "non\u00a0breaking\u00a0space",
        "\u00a0lead nbsp",
        "trail nbsp\u00a0",
        "ideographic\u3000space",
        "\u3000\u3000double ideographic",
        "em\u2003space and thin\u2009space",
        "line\u2028separator",
        "next\u0085line",
        "vertical\u000btab and form\u000cfeed",
        "unit\u001fseparator\u001crecord",
        "zero\u200bwidth space",
        " \u00a0 \u00a0x",
        "a\u00a0 b",
        "\n \n\n \n\n\n \t \t\t \t\n  \n   \n    \n     \n",
        " " * 40,
        "a" + " " * 17 + "b",
    ]
    numbers_punct = [
        "3",
        "33",
        "333",
        "3333",
        "33333",
        "333333333",
        "3.14159",
        "1,000,000",
        "-42",
        "+7e-10",
        "2026-12-14T17:32:35Z",
        "v1.2.3-rc4",
        "call 555-0100 now",
        "Ⅻ roman twelve and ² superscript and ½ half",
        "٣٤٥ arabic-indic digits",
        "１２３ fullwidth digits",
        "!!!!!!",
        "...",
        "?!?!",
        "--- *** ###",
        "(){}[]<>",
        "a.b,c;d:e",
        "email@example.com",
        "https://example.com/path?q=1&r=2#frag",
        "C++ and C# and F#",
        "x = y + z * 2 / 3 % 4",
        "#include <stdio.h>",
        "def f(x):\n    return x ** 2\n",
        "    Hello\n    Hello",
        " (",
        "\n =",
        "' era",
        "$100 or €90 or £80 or ¥1000",
        "50% off!!!",
        "_under_score_",
        "~tilde~",
        "^caret^",
        "\\backslash\\",
        "|pipe|",
    ]
    unicode = [
        "Führer",
        "Äpfel",
        "ied 4 ½ months",
        "café crème brûlée",
        "naïve façade jalapeño",
        "Cửa Việt",
        "Ærøskøbing Ångström",
        "straße STRASSE",
        "нещо на Български",
        "Привет, мир! Как дела?",
        "Ёлка и ёжик",
        "مرحبا بالعالم",
        "السلام عليكم ورحمة الله",
        "שלום עולם",
        "Γειά σου Κόσμε",
        "日本語のテキスト",
        "我想在apple工作1314151天～",
        "你好，世界！",
        "한국어 문장입니다",
        "กรุงเทพมหานคร",
        "कृपया मछली उठाओ",
        "កាន់តែពិសេសអាចខលចេញ",
        "e\u0301 combining acute",
        "n\u0303o combining tilde",
        "a\u0308\u0304 stacked marks",
        "\u0301 leading combining mark",
        "Z\u0351\u0352\u0353algo",
        "🦙",
        " this is 🦙.cpp",
        "🚀 (normal) 😶\u200d🌫️ (multiple emojis concatenated) ✅ (only emoji that has its own token)",
        "👨\u200d👩\u200d👧\u200d👦 family",
        "👍🏽 thumbs",
        "🏳️\u200d🌈 flag",
        "🇯🇵🇺🇸 flags",
        "fish 🐟 on towel 🧻",
        "Hello, y'all! How are you 😁 ?",
        "mixed: abc日本def",
        "Ⓐ circled and ﬁ ligature",
        "\ufeffbom at start",
        "private\ue000use",
        "𝔘𝔫𝔦𝔠𝔬𝔡𝔢 math letters",
        "tab\tand\u00a0nbsp\u3000ideo",
        "\u0000nul and \u007fdel",
        "soft\u00adhyphen",
    ]
    special = [
        "</s>",
        "<pad>",
        "a</s>b",
        "</s></s>",
        "<pad></s><pad>",
        "hello </s> world",
        "hello</s>world",
        "  </s>  ",
        "\n</s>\n",
        "<s>",
        "<unk>",
        "<s> <unk> <pad>x",
        "</s",
        "<pad",
        "</s >",
        "<</s>>",
        "pick fish</s>place fish<pad>",
        "<|endoftext|>",
        "a<|endoftext|>b",
    ]
    llama = [
        "Hello world",
        " Hello world",
        "Hello World",
        " Hello World",
        " Hello World!",
        "Hello, world!",
        " Hello, world!",
        "w048 7tuijk dsdfhu",
        " discards",
        "3333333",
        "33333333",
        "\t\n",
    ]
    long = [
        "The quick brown fox jumps over the lazy dog. " * 5,
        "pick fish, place fish on paper towel. " * 8,
        "ab" * 60,
        "a" * 200,
        "!" * 50,
        "\n" * 20,
        "é" * 30,
    ]
    texts: list[str] = []
    seen: set[str] = set()
    for t in robot + whitespace + numbers_punct + unicode + special + llama + long:
        if t not in seen:
            seen.add(t)
            texts.append(t)
    return texts


# --------------------------------------------------------------------------------------------
# A port of the slow GPT2Tokenizer of transformers 4.x (tokenization_gpt2.py), as reference
# --------------------------------------------------------------------------------------------


def _bytes_to_unicode() -> dict[int, str]:
    bs = list(range(ord("!"), ord("~") + 1)) + list(range(ord("¡"), ord("¬") + 1)) + list(range(ord("®"), ord("ÿ") + 1))
    cs = bs[:]
    n = 0
    for b in range(256):
        if b not in bs:
            bs.append(b)
            cs.append(256 + n)
            n += 1
    return dict(zip(bs, [chr(c) for c in cs]))


class SlowGPT2:
    """transformers 4.x `GPT2Tokenizer` semantics (the algorithm of ARCH_SPEC §3.2)."""

    def __init__(self, vocab_path, merges_path, specials: list[str], bos: str | None, add_bos: bool):
        import regex

        with open(vocab_path, encoding="utf-8") as f:
            self.encoder = json.load(f)
        self.decoder = {v: k for k, v in self.encoder.items()}
        with open(merges_path, encoding="utf-8") as f:
            bpe_merges = f.read().split("\n")[1:-1]
        bpe_merges = [tuple(m.split()) for m in bpe_merges]
        self.bpe_ranks = dict(zip(bpe_merges, range(len(bpe_merges))))
        self.byte_encoder = _bytes_to_unicode()
        self.byte_decoder = {v: k for k, v in self.byte_encoder.items()}
        self.pat = regex.compile(r"""'s|'t|'re|'ve|'m|'ll|'d| ?\p{L}+| ?\p{N}+| ?[^\s\p{L}\p{N}]+|\s+(?!\S)|\s+""")
        self.specials = sorted(set(specials), key=len, reverse=True)
        self.unk = "<|endoftext|>" if "<|endoftext|>" in self.encoder else "</s>"
        self.bos = bos
        self.add_bos = add_bos
        self.cache: dict[str, str] = {}

    def bpe(self, token: str) -> str:
        if token in self.cache:
            return self.cache[token]
        word = tuple(token)
        pairs = {(word[i], word[i + 1]) for i in range(len(word) - 1)}
        if not pairs:
            return token
        while True:
            bigram = min(pairs, key=lambda pair: self.bpe_ranks.get(pair, float("inf")))
            if bigram not in self.bpe_ranks:
                break
            first, second = bigram
            new_word = []
            i = 0
            while i < len(word):
                try:
                    j = word.index(first, i)
                except ValueError:
                    new_word.extend(word[i:])
                    break
                else:
                    new_word.extend(word[i:j])
                    i = j
                if word[i] == first and i < len(word) - 1 and word[i + 1] == second:
                    new_word.append(first + second)
                    i += 2
                else:
                    new_word.append(word[i])
                    i += 1
            word = tuple(new_word)
            if len(word) == 1:
                break
            pairs = {(word[i], word[i + 1]) for i in range(len(word) - 1)}
        out = " ".join(word)
        self.cache[token] = out
        return out

    def _split_specials(self, text: str) -> list[tuple[bool, str]]:
        """Leftmost-longest split on the special tokens (what the 4.x Trie does here)."""
        out: list[tuple[bool, str]] = []
        i = start = 0
        while i < len(text):
            hit = next((s for s in self.specials if text.startswith(s, i)), None)
            if hit is None:
                i += 1
                continue
            if start < i:
                out.append((False, text[start:i]))
            out.append((True, hit))
            i += len(hit)
            start = i
        if start < len(text):
            out.append((False, text[start:]))
        return out

    def encode_plain(self, text: str) -> list[int]:
        ids: list[int] = []
        for is_special, chunk in self._split_specials(text):
            if is_special:
                ids.append(self.encoder[chunk])
                continue
            for token in self.pat.findall(chunk):
                token = "".join(self.byte_encoder[b] for b in token.encode("utf-8"))
                for piece in self.bpe(token).split(" "):
                    ids.append(self.encoder.get(piece, self.encoder[self.unk]))
        return ids

    def encode(self, text: str) -> list[int]:
        ids = self.encode_plain(text)
        return ([self.encoder[self.bos]] + ids) if self.add_bos else ids

    def decode(self, ids: list[int], skip_special_tokens: bool) -> str:
        special_ids = {self.encoder[s] for s in self.specials}
        out: list[str] = []
        buf: list[str] = []

        def flush():
            if buf:
                data = bytearray(self.byte_decoder[c] for c in "".join(buf))
                out.append(data.decode("utf-8", errors="replace"))
                buf.clear()

        for i in ids:
            if i in special_ids:
                if skip_special_tokens:
                    continue
                flush()
                out.append(self.decoder[i])
            else:
                buf.append(self.decoder[i])
        flush()
        return "".join(out)


# --------------------------------------------------------------------------------------------
# Writing the goldens
# --------------------------------------------------------------------------------------------


def _opt_source_dir() -> pathlib.Path:
    src = pathlib.Path(__file__).resolve().parents[1] / "data" / "opt-bpe"
    if not (src / "vocab.json").is_file() or not (src / "merges.txt").is_file():
        if (_SHARED_OPT / "vocab.json").is_file():
            src.mkdir(parents=True, exist_ok=True)
            for name in ("vocab.json", "merges.txt"):
                shutil.copyfile(_SHARED_OPT / name, src / name)
        else:
            raise FileNotFoundError(f"{src}: expected vocab.json and merges.txt (the OPT-ordered BPE files)")
    return src


ADDED_TEXTS = [
    "<image>a",
    "<image><image> pick fish",
    "x日本y",
    "日本語",
    "aĠzz b",
    " zz",
    "</s><image>",
    "Question: what next? Answer:",
]


def _added_tokens_section(slow_dir: pathlib.Path, fast_dir: pathlib.Path) -> dict:
    """OPT plus added tokens beyond the vocabulary (BLIP-2 appends `<image>` = 50265 this way):
    a special one and two ordinary ones, one with characters outside the byte table. Built from
    `opt-fast/` with `add_tokens` and, for the vocab.json + merges.txt route, from `opt-slow/` with
    the same tokens in `added_tokens_decoder`; both must agree."""
    import tempfile

    from tokenizers import AddedToken
    from transformers import AutoTokenizer

    fast = AutoTokenizer.from_pretrained(str(fast_dir), local_files_only=True)
    fast.add_tokens([AddedToken("<image>", normalized=False, special=True)], special_tokens=True)
    fast.add_tokens(["日本", "Ġzz"])
    with tempfile.TemporaryDirectory() as tmp:
        fast.save_pretrained(tmp)
        with open(pathlib.Path(tmp) / "tokenizer.json", encoding="utf-8") as f:
            added_tokens = json.load(f)["added_tokens"]
        slow_tmp = pathlib.Path(tmp) / "slow"
        slow_tmp.mkdir()
        for name in ("vocab.json", "merges.txt", "special_tokens_map.json"):
            shutil.copyfile(slow_dir / name, slow_tmp / name)
        cfg = dict(OPT_TOKENIZER_CONFIG)
        cfg["added_tokens_decoder"] = {
            str(t["id"]): {k: v for k, v in t.items() if k != "id"} for t in added_tokens if t["id"] >= 50265
        }
        with open(slow_tmp / "tokenizer_config.json", "w", encoding="utf-8") as f:
            json.dump(cfg, f)
        slow = AutoTokenizer.from_pretrained(str(slow_tmp), local_files_only=True)
        cases = []
        for text in ADDED_TEXTS:
            ids = fast(text).input_ids
            case = {
                "text": text,
                "ids": ids,
                "ids_plain": fast(text, add_special_tokens=False).input_ids,
                "decoded": fast.decode(ids, skip_special_tokens=True),
                "decoded_with_special": fast.decode(ids, skip_special_tokens=False),
            }
            _check_same("added (slow)", text, "ids", ids, slow(text).input_ids)
            _check_same("added (slow)", text, "decoded", case["decoded"], slow.decode(ids, skip_special_tokens=True))
            cases.append(case)
        assert len(fast) == len(slow) == 50268, (len(fast), len(slow))
    return {
        "added_tokens": added_tokens,
        "added_tokens_decoder": cfg["added_tokens_decoder"],
        "vocab_size": len(fast),
        "cases": cases,
    }


def _gpt2_dir(out_dir: pathlib.Path) -> pathlib.Path:
    """`out_dir/gpt2/`, filled from the repository's fixtures (or shared/) when it is missing."""
    gpt2_dir = out_dir / "gpt2"
    if (gpt2_dir / "vocab.json").is_file() and (gpt2_dir / "merges.txt").is_file():
        return gpt2_dir
    repo_copy = pathlib.Path(__file__).resolve().parents[2] / "tests" / "fixtures" / "tokenizer" / "gpt2"
    for src in (repo_copy, _SHARED_GPT2):
        if (src / "vocab.json").is_file() and (src / "merges.txt").is_file():
            gpt2_dir.mkdir(parents=True, exist_ok=True)
            for name in ("vocab.json", "merges.txt"):
                shutil.copyfile(src / name, gpt2_dir / name)
            return gpt2_dir
    raise FileNotFoundError(f"{gpt2_dir}: expected the GPT-2 vocab.json and merges.txt")


def _check_same(label: str, text: str, what: str, a, b) -> None:
    if a != b:
        raise AssertionError(f"{label}: {what} differ for {text!r}:\n  {a!r}\n  {b!r}")


def _cases(text_list, toks: dict, ref: SlowGPT2) -> list[dict]:
    """Encode every text with each tokenizer in `toks` and with `ref`; all must agree."""
    cases = []
    names = list(toks)
    for text in text_list:
        first = toks[names[0]]
        ids = first(text).input_ids
        ids_plain = first(text, add_special_tokens=False).input_ids
        decoded = first.decode(ids, skip_special_tokens=True)
        decoded_sp = first.decode(ids, skip_special_tokens=False)
        for name in names[1:]:
            t = toks[name]
            _check_same(name, text, "ids", ids, t(text).input_ids)
            _check_same(name, text, "ids_plain", ids_plain, t(text, add_special_tokens=False).input_ids)
            _check_same(name, text, "decoded", decoded, t.decode(ids, skip_special_tokens=True))
            _check_same(name, text, "decoded_with_special", decoded_sp, t.decode(ids, skip_special_tokens=False))
        _check_same("slow port", text, "ids", ids, ref.encode(text))
        _check_same("slow port", text, "ids_plain", ids_plain, ref.encode_plain(text))
        _check_same("slow port", text, "decoded", decoded, ref.decode(ids, True))
        _check_same("slow port", text, "decoded_with_special", decoded_sp, ref.decode(ids, False))
        cases.append(
            {"text": text, "ids": ids, "ids_plain": ids_plain, "decoded": decoded, "decoded_with_special": decoded_sp}
        )
    return cases


def _ranges(flags) -> list[list[int]]:
    """[[first, last], ...] of the code points whose flag is set."""
    out: list[list[int]] = []
    for c, on in flags:
        if not on:
            continue
        if out and out[-1][1] == c - 1:
            out[-1][1] = c
        else:
            out.append([c, c])
    return out


def unicode_classes() -> dict:
    """The `\\p{L}`, `\\p{N}` and `\\s` classes of the pre-tokenizer regex, for every code point, as
    the `tokenizers` ByteLevel pre-tokenizer (Oniguruma) sees them, found with probes whose split
    depends only on the class of `c`:

    * `"a" + c` is one piece iff `c` is a letter; `"1" + c` is one piece iff `c` is a number;
    * `"x" + c + c + "x"` is four pieces iff `c` is whitespace other than U+0020.

    Python's `regex` module is also recorded (counts only): it may follow a newer Unicode version.
    """
    import regex
    from tokenizers import pre_tokenizers

    split = pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=True).pre_tokenize_str
    points = [c for c in range(0x110000) if not 0xD800 <= c <= 0xDFFF]
    letters = [(c, len(split("a" + chr(c))) == 1) for c in points]
    numbers = [(c, len(split("1" + chr(c))) == 1) for c in points]
    spaces = [(c, c == 0x20 or len(split("x" + chr(c) * 2 + "x")) == 4) for c in points]
    re_l, re_n, re_s = (regex.compile(p) for p in (r"\p{L}", r"\p{N}", r"\s"))
    return {
        "generator": GENERATOR,
        "engine": "tokenizers ByteLevel pre-tokenizer (Oniguruma)",
        "L": _ranges(letters),
        "N": _ranges(numbers),
        "S": _ranges(spaces),
        "counts": {"L": sum(f for _, f in letters), "N": sum(f for _, f in numbers), "S": sum(f for _, f in spaces)},
        "python_regex": {
            "version": regex.__version__,
            "L": sum(1 for c in points if re_l.match(chr(c))),
            "N": sum(1 for c in points if re_n.match(chr(c))),
            "S": sum(1 for c in points if re_s.match(chr(c))),
        },
    }


def write_tokenizer_goldens(out_dir: pathlib.Path) -> None:
    """Write `opt-slow/`, `opt-fast/` and `cases.json` under `out_dir` (see the module docstring)."""
    import tokenizers
    import transformers
    from transformers import AutoTokenizer, GPT2Tokenizer

    out_dir = pathlib.Path(out_dir)
    src = _opt_source_dir()

    slow_dir = out_dir / "opt-slow"
    fast_dir = out_dir / "opt-fast"
    slow_dir.mkdir(parents=True, exist_ok=True)
    for name in ("vocab.json", "merges.txt"):
        shutil.copyfile(src / name, slow_dir / name)
    with open(slow_dir / "tokenizer_config.json", "w", encoding="utf-8") as f:
        json.dump(OPT_TOKENIZER_CONFIG, f, indent=2)
        f.write("\n")
    with open(slow_dir / "special_tokens_map.json", "w", encoding="utf-8") as f:
        json.dump(OPT_SPECIAL_TOKENS_MAP, f, indent=2)
        f.write("\n")

    from_slow = AutoTokenizer.from_pretrained(str(slow_dir), local_files_only=True)
    if fast_dir.exists():
        shutil.rmtree(fast_dir)
    from_slow.save_pretrained(str(fast_dir))
    from_fast = AutoTokenizer.from_pretrained(str(fast_dir), local_files_only=True)

    for t in (from_slow, from_fast):
        assert (t.bos_token_id, t.eos_token_id, t.unk_token_id, t.pad_token_id) == (2, 2, 2, 1), t
        assert len(t) == 50265, len(t)

    texts = corpus()
    opt_ref = SlowGPT2(slow_dir / "vocab.json", slow_dir / "merges.txt", ["</s>", "<pad>"], "</s>", True)
    opt_cases = _cases(texts, {"opt-slow": from_slow, "opt-fast": from_fast}, opt_ref)

    # add_prefix_space=True (ByteLevel puts a space before each text segment between added
    # tokens that does not start with one); the Rust test writes the matching config itself.
    prefix_tok = AutoTokenizer.from_pretrained(str(slow_dir), local_files_only=True, add_prefix_space=True)
    prefix_texts = [t for t in texts if len(t) < 80]
    prefix_cases = [
        {"text": t, "ids": prefix_tok(t).input_ids, "ids_plain": prefix_tok(t, add_special_tokens=False).input_ids}
        for t in prefix_texts
    ]

    added_section = _added_tokens_section(slow_dir, fast_dir)

    # Decoding arbitrary id sequences: split UTF-8 sequences (U+FFFD), special ids, every region
    # of the vocabulary. Fixed seed.
    import random

    rng = random.Random(20261214)
    id_lists = [[i] for i in (0, 1, 2, 3, 4, 50118, 50264)]
    for c in opt_cases:
        if any(ord(ch) > 0x7F for ch in c["text"]) and len(c["ids_plain"]) > 1:
            id_lists.append(c["ids_plain"][: len(c["ids_plain"]) // 2])
            id_lists.append(c["ids_plain"][1:])
    for _ in range(80):
        id_lists.append([rng.randrange(50265) for _ in range(rng.randrange(1, 9))])
    decode_cases = []
    for ids in id_lists:
        d_skip = from_fast.decode(ids, skip_special_tokens=True)
        d_keep = from_fast.decode(ids, skip_special_tokens=False)
        _check_same("opt-slow", repr(ids), "decode", d_skip, from_slow.decode(ids, skip_special_tokens=True))
        _check_same("opt-slow", repr(ids), "decode", d_keep, from_slow.decode(ids, skip_special_tokens=False))
        decode_cases.append({"ids": ids, "decoded": d_skip, "decoded_with_special": d_keep})

    gpt2_dir = _gpt2_dir(out_dir)
    gpt2 = GPT2Tokenizer.from_pretrained(str(gpt2_dir), local_files_only=True)
    assert gpt2.bos_token_id == 50256 and gpt2.eos_token_id == 50256, gpt2
    gpt2_ref = SlowGPT2(gpt2_dir / "vocab.json", gpt2_dir / "merges.txt", ["<|endoftext|>"], None, False)
    gpt2_cases = _cases(texts, {"gpt2": gpt2}, gpt2_ref)

    doc = {
        "generator": GENERATOR,
        "transformers": transformers.__version__,
        "tokenizers": tokenizers.__version__,
        "opt": "opt-slow/ and opt-fast/ (add_bos_token, </s>=2, <pad>=1)",
        "gpt2": "gpt2/vocab.json + merges.txt, no BOS",
        "cases": opt_cases,
        "gpt2_cases": gpt2_cases,
        "prefix_space_cases": prefix_cases,
        "decode_cases": decode_cases,
        "added_tokens": added_section,
    }
    with open(out_dir / "cases.json", "w", encoding="utf-8") as f:
        json.dump(doc, f, ensure_ascii=False, indent=1)
        f.write("\n")
    classes = unicode_classes()
    with open(out_dir / "unicode-classes.json", "w", encoding="utf-8") as f:
        json.dump(classes, f)
        f.write("\n")
    print(
        f"wrote {len(opt_cases)} OPT, {len(gpt2_cases)} GPT-2, {len(prefix_cases)} add_prefix_space and "
        f"{len(decode_cases)} decode cases to {out_dir / 'cases.json'}, and {out_dir / 'unicode-classes.json'}"
    )


if __name__ == "__main__":  # pragma: no cover - convenience for running this module alone
    import sys

    write_tokenizer_goldens(pathlib.Path(sys.argv[1] if len(sys.argv) > 1 else "tests/fixtures/tokenizer"))
