"""Expected values for `avblip-eval` (coco-caption BLEU / METEOR 1.5 / PTB tokenizer).

`write_eval_goldens(out_dir)` builds a deterministic corpus of >= 200 hypothesis /
reference sets (several references for some ids, punctuation, contractions, numbers,
unicode, an empty hypothesis), runs the real pycocoevalcap 1.2 pipeline on it
(PTBTokenizer via its Java wrapper, BLEU via its Python scorer, METEOR via its
`meteor-1.5.jar -stdio -l en -norm` wrapper) and writes JSON fixtures:

* `corpus.json`   - `{"refs": {id: [str]}, "hyps": {id: str}, "order": [id]}` (raw strings)
* `expected.json` - PTB output of every caption, BLEU (corpus + per segment),
                    METEOR (final + per segment + the jar's sufficient statistics).
* `ptb_cases.json` - tricky single lines and the jar's raw PTB output for each
                    (before coco's punctuation filter).
* `spec56.json`   - the ARCH_SPEC section 5.6 example, recomputed.

Needs the weights-tools venv (pycocoevalcap==1.2 with its jars) and `java` on PATH.
"""

from __future__ import annotations

import json
import os
import random
import subprocess
import tempfile
from pathlib import Path

SEED = 20261214

# ---------------------------------------------------------------------------
# Corpus
# ---------------------------------------------------------------------------

VERBS = ["pick", "place", "put", "grab", "take", "wipe", "clean", "pour", "move", "lift",
         "push", "pull", "open", "close", "set", "hold", "carry", "drop", "rinse", "wash"]
VERB_FORMS = {"pick": ["picks", "picked", "picking"], "place": ["places", "placed", "placing"],
              "put": ["puts", "putting"], "wipe": ["wipes", "wiped", "wiping"],
              "pour": ["pours", "poured", "pouring"], "move": ["moves", "moved", "moving"],
              "clean": ["cleans", "cleaned", "cleaning"], "lift": ["lifts", "lifted"],
              "wash": ["washes", "washed", "washing"], "carry": ["carries", "carried"]}
OBJECTS = ["cup", "mug", "fish", "towel", "sponge", "bowl", "plate", "knife", "fork", "spoon",
           "bottle", "box", "lid", "pan", "pot", "apple", "banana", "tomato", "cloth", "glass",
           "dish", "dishes", "cups", "knives", "tomatoes", "boxes", "table", "desk", "sink"]
ADJ = ["red", "blue", "small", "large", "big", "little", "clean", "dirty", "empty", "full",
       "wooden", "metal", "green", "white", "hot", "cold"]
PLACES = ["the table", "the towel", "the sink", "the counter", "the shelf", "the tray",
          "the plate", "the desk", "the stove", "the drawer", "the cutting board", "the rack"]
PREPS = ["on", "in", "onto", "into", "under", "next to", "near", "beside", "above", "behind"]
CONNECT = [", ", " and ", " then ", ", then ", " and then ", "; ", ". ", " after that ", " - "]
EXTRA = [
    "Don't drop the cup!", "The robot's arm can't reach it.", "It's done.", "I'm ready, aren't you?",
    "Place 2 cups on the table.", "Pour 1,000 ml of water.", "Move it 3.5 cm to the left.",
    "Wait... then pick it up.", "Pick up the \"red\" cup.", "Put the cup (carefully) down.",
    "Use the café's towel.", "Wipe the naïve robot's Straße-sign.", "Clean the 日本 plate.",
    "Take the well-known state-of-the-art sponge.", "Grab the cup -- quickly.",
    "Set the 2nd plate at 10:30.", "Open the lid; pour the soup.", "Is the cup empty?",
    "Yes!", "No, it isn't.", "Rinse the glass, dry it, and store it.", "Hold the knife's handle.",
    "Cut 1/2 of the tomato.", "They're washing the dishes.", "We've finished.", "He'd like tea.",
    "You'll see.", "Pick up the cup, please.", "Lift the box: it's heavy.", "Turn the knob 90 degrees.",
    "Put the U.S. flag on the desk.", "Mr. Robot picks the fish.", "The robot picks up the fish.",
    "Place the fish onto the towel.", "Grasp the mug and set it down.", "Pick the fish up.",
]


def _phrase(rng: random.Random, verb: str | None = None) -> str:
    v = verb or rng.choice(VERBS)
    if v in VERB_FORMS and rng.random() < 0.25:
        v = rng.choice(VERB_FORMS[v])
    obj = rng.choice(OBJECTS)
    np = ("the " if rng.random() < 0.6 else "") + (rng.choice(ADJ) + " " if rng.random() < 0.3 else "") + obj
    if v.startswith("pick") and rng.random() < 0.4:
        return f"{v} up {np}"
    if rng.random() < 0.55:
        return f"{v} {np} {rng.choice(PREPS)} {rng.choice(PLACES)}"
    return f"{v} {np}"


def _command(rng: random.Random, steps: int) -> str:
    parts = [_phrase(rng) for _ in range(steps)]
    out = parts[0]
    for p in parts[1:]:
        out += rng.choice(CONNECT) + p
    if rng.random() < 0.3:
        out = out[0].upper() + out[1:]
    if rng.random() < 0.4:
        out += rng.choice([".", "!", " .", "?", ""])
    return out


def _perturb(rng: random.Random, s: str) -> str:
    """A hypothesis: drop / swap / substitute words of a reference."""
    words = s.split()
    if not words:
        return s
    ops = rng.randint(0, 3)
    for _ in range(ops):
        r = rng.random()
        if r < 0.3 and len(words) > 1:
            del words[rng.randrange(len(words))]
        elif r < 0.5 and len(words) > 1:
            i = rng.randrange(len(words) - 1)
            words[i], words[i + 1] = words[i + 1], words[i]
        elif r < 0.8:
            i = rng.randrange(len(words))
            pool = rng.choice([VERBS, OBJECTS, ADJ])
            words[i] = rng.choice(pool)
        else:
            words.insert(rng.randrange(len(words) + 1), rng.choice(["the", "a", "then", "and", "it", "up"]))
    return " ".join(words)


def build_corpus(n: int = 240) -> tuple[dict[str, list[str]], dict[str, str], list[str]]:
    rng = random.Random(SEED)
    refs: dict[str, list[str]] = {}
    hyps: dict[str, str] = {}
    order: list[str] = []
    for k in range(n):
        cid = f"c{k:03d}"
        nref = rng.choice([1, 1, 1, 2, 3, 5])
        base = _command(rng, rng.randint(1, 4))
        rs = [base]
        for _ in range(nref - 1):
            rs.append(_perturb(rng, base) if rng.random() < 0.5 else _command(rng, rng.randint(1, 3)))
        if k % 7 == 3:
            rs[rng.randrange(len(rs))] = rng.choice(EXTRA)
        r = rng.random()
        if r < 0.15:
            hyp = rs[0]
        elif r < 0.25:
            hyp = rng.choice(EXTRA)
        elif r < 0.35:
            hyp = _command(rng, rng.randint(1, 3))
        else:
            hyp = _perturb(rng, rng.choice(rs))
        refs[cid] = rs
        hyps[cid] = hyp
        order.append(cid)
    # Hand-written sets: exact copies, empty hypothesis, synonyms, stems, paraphrases, unicode.
    special = [
        (["pick fish, place fish on the towel", "Pick the fish and place it on the towel."], "pick fish, place fish on towel"),
        (["pick up cup"], "pick cup"),
        (["pick sponge, wipe table, place sponge on sink"], "pick sponge, wipe table"),
        (["put the cup on the table"], ""),
        (["put the cup on the table"], "put the cup on the table"),
        (["place the mug onto the desk"], "put the cup on the table"),
        (["the robot is placing the fishes"], "the robot placed a fish"),
        (["grab the bottle and pour the water into the glass"], "take the bottle and pour water in the glass"),
        (["Don't touch the robot's arm!"], "do not touch the arm of the robot"),
        (["It's 3.5 kg, isn't it?", "it weighs 3.5 kilograms"], "it is 3.5 kg"),
        (["Move the café table 10 cm.", "shift the cafe table by 10 cm"], "move the café table 10 cm"),
        (["“Pick” the ‘red’ cup — now."], "pick the red cup now"),
        (["He said \"wipe the table\" (twice)."], "he said wipe the table twice"),
        (["a b c d e f g"], "g f e d c b a"),
        (["the the the the"], "the"),
        (["x"], "x"),
        (["pick up the cup and then put it in the sink", "lift the cup and put it into the sink", "pick the cup, sink it"], "pick up the cup then place it in the sink"),
        (["1,000 robots picked 2,500 cups in 3.5 hours"], "1000 robots pick 2500 cups in 3.5 hours"),
        (["as soon as possible pick it up"], "pick it up as soon as possible"),
        (["in order to clean the table, wipe it"], "wipe the table to clean it"),
        # The jar's look-ahead crosses caption boundaries (all captions are one file): a caption
        # ending in "x." / "U.S." is tokenized differently when the next one starts with "The".
        (["Pick item x.", "Then place it on plate B.", "The plate is made in the U.S."], "pick the item from the U.S."),
        (["The robot picks item x.", "pick item x"], "The robot picks item x."),
        (["Then wipe it, etc.", "The end."], "Then wipe it etc."),
    ]
    for j, (rs, h) in enumerate(special):
        cid = f"s{j:02d}"
        refs[cid] = list(rs)
        hyps[cid] = h
        order.append(cid)
    return refs, hyps, order


PTB_CASES = [
    "Pick the fish, and place it on the towel.",
    "Don't put the robot's cup there; it's John's.",
    "\"Hello,\" she said. 'Quoted' `ticks' ``double''",
    "I can't, won't, shouldn't. They're we've I'll he'd I'm",
    "The cost is $1,000.50 or 3.5 kg, 2nd place, 10:30 am, 1/2 cup.",
    "Wait... what?! Really?? ... ok.",
    "well-known state-of-the-art co-operate -- dash - dash",
    "em—dash en–dash",
    "U.S. Mr. Smith e.g. i.e. etc. Inc. Jan. 5",
    "(brackets) [square] {curly}",
    "visit http://www.example.com/path?x=1 now",
    "mail me@example.com now",
    "café naïve Straße 日本語 ñ Ünïcödé",
    "cannot gonna wanna gotta",
    "It's 5 o'clock. rock 'n' roll. 1990's",
    "pick  up   the    cup\twith tab",
    "",
    "a",
    "A.",
    "PICK UP THE CUP!",
    "3.5 -2 +4 1,000,000 .5 12:55",
    "robots' arms",
    "the cup's handle isn't broken",
    "x & y @ z # 5 % 6 * 7 + 8 = 9",
    # more: fractions, THINGA, currency, clitics, curly quotes, numbers
    '5 7/8 cups',
    'AT&T and Q&A',
    '$5 #1 50% 12.5% US$ 5',
    'don\'t! "quoted" text \'single\' quotes',
    'e-mail 3-4 x--y 1.5-2.0',
    '...start ?!? hello!!!',
    'Mr.Smith a/b/c and/or pick-up',
    "I've we'd've Y'know c'mon O'Neil rock'n'roll",
    "don’t it’s ‘quoted’ café’s naïve's",
    'the robots’ arms',
    '“double curly” quotes',
    'put it (now) [please]',
    'pick up the cup , then place it .',
    '-hello- -5 - 5',
    '1st 2nd 3rd 4th 10th',
    'no.5 No.5 #5',
    'he said: "go!"',
    "the 'cup' is 'red'",
    "'cause 'em",
    "isn't aren't wasn't weren't hasn't haven't hadn't doesn't didn't couldn't wouldn't mustn't needn't",
    "i'd you'd she'll they'll it'll",
    "WHAT'S THAT? DON'T!",
    "l'orange d'Avignon",
    'ok.then',
    'co-op 12-year-old',
    'O.K. ok.',
    '10.5.3 1.2.3.4',
    '3:00pm 9am',
    'x=y+z',
    # sentence-final periods after acronyms / abbreviations / single letters
    'pick item x.',
    'pick item X.',
    'the x. Then go',
    'the X. Then go',
    'the x. then go',
    'plan A. then',
    'U.S. then',
    'U.S.  then',
    'U.S. Then',
    'U.S.',
    'end etc.',
    'etc. Then',
    'etc.  then',
    'Jan. Then',
    'Mr. Then',
    'a.m. Then',
    'I. Then',
    'no. 5',
    'No. 5',
    'no. Then',
    'the cup. The plate.',
    'e.g. The',
    'vs. Then',
    'hello.World',
    '3.5. Then',
    'cups... Then',
    'U.S.A. Then',
    "it's. Then",
    'St. Then',
    'Sept. Then',
    'then wash. Then dry',
    'then wash.',
    'the sun. Then',
    'on sat. Then',
    'on mon. Then',
    'on fri. Then',
    'i feel ill. Then',
    'the mass. Then',
    'in la. Then',
    'miss. Then',
    'a col. Then',
    'the gen. Then',
    'al. Then',
    'fig. 5',
    'fig. Then',
    'the art. Then',
    'pp. 5',
    'ca. 5',
    'op. Then',
    'jr. Then',
    'ave. Then',
    'm. Then',
    'dept. Then',
    'co. Then',
    'the co. then',
    'wash. then',
    'calif. Then',
    'mar. Then',
    'ind. Then',
    'tex. Then',
    'ext. Then',
    'est. Then',
    'seq. Then',
    'rd. Then',
    'ltd. then',
]

FUZZ_TOKENS = [
    "pick", "the", "cup", "Fish", "don't", "it's", "robot's", "U.S.", "Mr.", "etc.", "e.g.", "3.5", "1,000", "10:30",
    "1/2", "well-known", "state-of-the-art", "(", ")", "[", "]", "\"", "'", "`", "--", "-", "...", "..", "?", "!", "?!",
    ",", ";", ":", "caf\u00e9", "na\u00efve", "\u65e5\u672c", "\U0001F600", "$5", "50%", "#3", "&", "AT&T", "can't",
    "won't", "cannot", "gonna", "o'clock", "'90s", "x.", "A.", "No.", "no. 5", "Inc.", "Jan.", "http://a.com/x",
    "me@x.org", "<b>", "\u2014", "\u2013", "\u201c", "\u201d", "\u2018", "\u2019", "I'm", "they're", "we've", "you'll",
    "he'd", "robots'", "ok.", "ok..", "3.", "2nd", "x=y", "a/b", "\u00dc", "Stra\u00dfe", "e-mail", "co-op.", "1990's",
    "'em", "y'all", "rock'n'roll", "5 7/8", "+4", "-2", ".5", "Wait", "Then", "THEN",
]


def fuzz_lines(n: int, glue: float, seed: int) -> list[str]:
    """Random lines of tricky tokens; `glue` is the probability of no space after a token."""
    rng = random.Random(seed)
    lines = []
    for _ in range(n):
        line = ""
        for _ in range(rng.randint(1, 8)):
            line += rng.choice(FUZZ_TOKENS) + ("" if rng.random() < glue else " ")
        lines.append(line.strip())
    return lines


# ---------------------------------------------------------------------------
# Running pycocoevalcap
# ---------------------------------------------------------------------------


def _coco_dir() -> Path:
    from pycocoevalcap.tokenizer import ptbtokenizer

    return Path(ptbtokenizer.__file__).resolve().parent.parent


def ptb_raw_lines(lines: list[str]) -> list[str]:
    """The jar's raw `-preserveLines -lowerCase` output, one line per input line."""
    jar = _coco_dir() / "tokenizer" / "stanford-corenlp-3.4.1.jar"
    with tempfile.NamedTemporaryFile("wb", delete=False, suffix=".txt") as f:
        f.write("\n".join(lines).encode())
        name = f.name
    try:
        out = subprocess.run(
            ["java", "-cp", str(jar), "edu.stanford.nlp.process.PTBTokenizer", "-preserveLines", "-lowerCase", name],
            check=True, capture_output=True,
        ).stdout.decode()
    finally:
        os.remove(name)
    got = out.split("\n")
    return got[: len(lines)]


def run_coco(refs: dict[str, list[str]], hyps: dict[str, str], order: list[str]) -> dict:
    from pycocoevalcap.bleu.bleu import Bleu
    from pycocoevalcap.meteor.meteor import Meteor
    from pycocoevalcap.tokenizer.ptbtokenizer import PTBTokenizer

    gts = {i: [{"caption": c} for c in refs[i]] for i in order}
    res = {i: [{"caption": hyps[i]}] for i in order}
    tok = PTBTokenizer()
    gts_t = tok.tokenize(gts)
    res_t = tok.tokenize(res)
    bleu, bleu_segs = Bleu(4).compute_score(gts_t, res_t, verbose=0)
    m = Meteor()
    stats = {i: m._stat(res_t[i][0], gts_t[i]) for i in order}
    meteor, meteor_segs = m.compute_score(gts_t, res_t)
    return {
        "ptb": {"refs": {i: gts_t[i] for i in order}, "hyps": {i: res_t[i][0] for i in order}},
        "bleu": {"corpus": list(bleu), "segments": {i: [bleu_segs[k][n] for k in range(4)] for n, i in enumerate(order)}},
        "meteor": {"final": meteor, "segments": {i: meteor_segs[n] for n, i in enumerate(order)}, "stats": stats},
    }


def write_eval_goldens(out_dir: str | os.PathLike) -> None:
    """Build the corpus, run pycocoevalcap 1.2 on it and write the JSON fixtures to `out_dir`."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    refs, hyps, order = build_corpus()
    (out / "corpus.json").write_text(json.dumps({"order": order, "refs": refs, "hyps": hyps}, ensure_ascii=False, indent=1))
    exp = run_coco(refs, hyps, order)
    (out / "expected.json").write_text(json.dumps(exp, ensure_ascii=False, indent=1))
    raw = ptb_raw_lines(PTB_CASES)
    (out / "ptb_cases.json").write_text(json.dumps([{"input": a, "jar": b} for a, b in zip(PTB_CASES, raw)], ensure_ascii=False, indent=1))
    # PTB fuzz: tokens separated by spaces (as captions are), and adversarially glued tokens.
    fuzz = {}
    for name, glue, seed in [("spaced", 0.0, 1), ("glued", 0.25, 7)]:
        lines = fuzz_lines(2000, glue, seed)
        fuzz[name] = [{"input": a, "jar": b} for a, b in zip(lines, ptb_raw_lines(lines))]
    (out / "ptb_fuzz.json").write_text(json.dumps(fuzz, ensure_ascii=False, indent=0))
    # ARCH_SPEC 5.6
    s_refs = {"1": ["pick fish, place fish on the towel", "Pick the fish and place it on the towel."], "2": ["pick up cup"],
              "3": ["pick sponge, wipe table, place sponge on sink"]}
    s_hyps = {"1": "pick fish, place fish on towel", "2": "pick cup", "3": "pick sponge, wipe table"}
    s = run_coco(s_refs, s_hyps, ["1", "2", "3"])
    want_bleu = [0.6065306596115452, 0.5349097626152762, 0.5249011454180272, 0.5064500821621801]
    assert all(abs(a - b) < 1e-12 for a, b in zip(s["bleu"]["corpus"], want_bleu)), s["bleu"]
    assert abs(s["meteor"]["final"] - 0.38182538731443644) < 1e-12, s["meteor"]
    (out / "spec56.json").write_text(json.dumps({"refs": s_refs, "hyps": s_hyps, "order": ["1", "2", "3"], **s}, ensure_ascii=False, indent=1))


if __name__ == "__main__":  # pragma: no cover - convenience for running this file alone
    import sys

    write_eval_goldens(sys.argv[1] if len(sys.argv) > 1 else "crates/eval/tests/fixtures")
