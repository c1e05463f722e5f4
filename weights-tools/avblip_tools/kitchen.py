"""Synthetic kitchen benchmark for AVBLIP (deterministic, seeded): recipes of 5-10 clips in docs/avblip-format.md.

Design rationale (one claim per sentence):

* Each clip has a *focus ingredient* X; consecutive clips of a recipe form runs that keep the same X (fetch, cut,
  add to the vessel, stir, finish), so the ingredient handled in one clip is usually handled in the next one too.
* The action (verbs, tools, places, vessel) is always clearly encoded in the clip's own video/image/audio features,
  so every model can get the verbs and places right and the remaining differences are about the object.
* In an *ambiguous* clip (about 45 % of focus clips) the image/video object component is a strong wrong
  "confuser" (usually of the same category: lettuce for cabbage) plus X and two distractors at equal weak
  strength, so the clip alone cannot tell X from the distractors and a baseline guesses.
* In a *clear* clip X alone is shown at full strength, and about 60 % of ambiguous clips have a clear clip with
  the same X within +-2 clips (a quarter of them only on the right side), so context Q-formers can copy the object
  from the neighbours: context > baseline, two-sided > left-only, +-2 >= +-1.
* Subtitle GloVe features carry the category of a named ingredient but its identity only weakly (same-category
  word vectors are nearly parallel, plus per-token noise: nearest-word decoding of a named ingredient is ~50 %
  right even knowing which token it is), so subtitles as *features* help little, as the paper found.
* Subtitles name X exactly in about a third of focus clips (narrated videos), paraphrase it ("them", "the
  veggies") or are invalid ([music], unrelated talk, Spanish/Japanese) or absent otherwise, so subtitle text
  conditioning fixes a part of the ambiguous clips: text > baseline.
* Descriptions (the VideoLLaMA3 stand-in) name the object correctly in most clips (~73 %) but are wrong more
  often on ambiguous clips (30 %, usually naming the confuser; 8 % generic, no object), so they help on their own
  and their errors are partly independent of the subtitle's: subtitle+description > either.
* Text fails (no exact subtitle and a wrong/missing description) on ~18 % of ambiguous clips that context resolves,
  and context fails on ~28 % that text resolves, so context + text is best (~90 % of ambiguous clips have at least
  one clean source); `probe()` shows the ordering with a linear classifier.
* Confirmation sentences are templated paraphrases of the same steps with random wording, so their scores are
  lower than the action scores but move with object accuracy in the same way.

Per-clip latent truth (focus, ambiguity, confuser, subtitle kind, description correctness) is written to
`kitchen_meta.json` next to the data so experiments can report per-condition accuracies; the sidecars contain only
the docs/avblip-format.md fields.

API:
  generate(out_dir, seed=0, preset="small", num_videos=None) -> dict (summary)
  load_split(data_dir, split) -> list of videos, each
      {"video_id": str, "duration": float, "annotations": [sidecar annotation dicts],
       "clips": [{"video": np.float32 [Tv,1024], "image": [Tv,768], "audio": [Ta,768],
                  "subtitle": [Tg,300] or None}],
       "meta": [per-clip latent truth dicts]}
  load_meta(data_dir) -> dict video_id -> list of per-clip latent dicts
  parse_actions(text) -> list of (primitive, object, preposition|None, place|None); raises ValueError
  check(seed=0, preset="small", num_videos=None) -> int (0 = ok)
  probe(data_dir) -> list of dicts (linear achievability probe: object accuracy per context spec / text source)
CLI: python -m avblip_tools kitchen --out DIR [--seed 0] [--videos N] [--preset small|full] | --check
     python -m avblip_tools kitchen --out DIR --probe
"""

from __future__ import annotations

import json
import re
import shutil
import tempfile
import time
import zlib
from pathlib import Path

import numpy as np

GENERATOR_VERSION = "kitchen-1"
FEATURES_FORMAT = "avblip-features-1"
DIMS = {"video": 1024, "image": 768, "audio": 768, "subtitle": 300}
PRESETS = {"small": 60, "full": 600}
SPLIT_FRACTIONS = (0.8, 0.1, 0.1)
LATENT = 64

# ---------------------------------------------------------------------------------------------------------------
# vocabulary

PRIMITIVES = {"open": "Open", "close": "Close", "pick": "Pick", "place": "Place", "pour": "Pour", "stir": "Stir",
              "turn on": "TurnOn", "turn off": "TurnOff", "wipe": "Wipe", "cut": "Cut", "scoop": "Scoop",
              "squeeze": "Squeeze"}
VERBS = list(PRIMITIVES)

INGREDIENTS = {
    "vegetable": ["onion", "garlic", "carrot", "potato", "tomato", "cabbage", "lettuce", "cucumber", "bell pepper",
                  "mushroom", "broccoli", "spinach", "celery", "zucchini"],
    "fruit": ["apple", "banana", "avocado", "strawberry", "mango"],
    "citrus": ["lemon", "lime", "orange", "grapefruit"],
    "protein": ["fish", "chicken", "beef", "pork", "shrimp", "tofu", "bacon", "egg"],
    "dairy": ["cheese", "butter"],
    "liquid": ["oil", "milk", "water", "soy sauce", "cream", "vinegar", "broth"],
    "dry": ["rice", "pasta", "noodles", "flour", "sugar", "salt"],
    "bread": ["bread", "tortilla", "dough"],
}
CATEGORY = {x: c for c, xs in INGREDIENTS.items() for x in xs}
TOOLS = ["knife", "spoon", "spatula", "ladle", "sponge"]
PLACES = ["pan", "pot", "bowl", "cutting board", "plate", "paper towel", "sink", "stove", "oven", "counter",
          "fridge", "tray", "colander", "blender", "microwave"]
OBJECTS = sorted(CATEGORY) + TOOLS + ["stove", "oven", "fridge", "blender", "microwave", "counter",
                                      "cutting board", "pan", "pot", "bowl", "tray"]
PREPOSITIONS = ["in", "on", "into", "from", "with", "over"]
IN_PLACES = {"pan", "pot", "bowl", "sink", "oven", "fridge", "colander", "blender", "microwave"}

# dish -> (vessel, ingredient pool)
DISHES = {
    "stir fry": ("pan", ["onion", "garlic", "carrot", "bell pepper", "broccoli", "mushroom", "chicken", "beef",
                         "shrimp", "tofu", "oil", "soy sauce", "noodles", "rice"]),
    "soup": ("pot", ["onion", "carrot", "potato", "celery", "cabbage", "tomato", "chicken", "broth", "water",
                     "cream", "noodles", "salt"]),
    "salad": ("bowl", ["lettuce", "tomato", "cucumber", "avocado", "cabbage", "spinach", "cheese", "lemon", "lime",
                       "oil", "vinegar", "apple", "bacon"]),
    "fried fish": ("pan", ["fish", "shrimp", "potato", "flour", "oil", "lemon", "egg", "bread", "salt"]),
    "pasta": ("pot", ["pasta", "tomato", "garlic", "onion", "mushroom", "cheese", "butter", "cream", "bacon",
                      "spinach", "oil", "salt", "water"]),
    "baking": ("tray", ["flour", "sugar", "butter", "egg", "milk", "dough", "apple", "banana", "strawberry",
                        "cream"]),
    "smoothie": ("blender", ["banana", "strawberry", "mango", "apple", "milk", "orange", "sugar", "spinach"]),
    "tacos": ("pan", ["tortilla", "beef", "chicken", "onion", "tomato", "lettuce", "cheese", "avocado", "lime"]),
    "rice bowl": ("pot", ["rice", "egg", "pork", "chicken", "cucumber", "carrot", "soy sauce", "water",
                          "spinach"]),
    "sandwich": ("plate", ["bread", "cheese", "tomato", "lettuce", "bacon", "egg", "butter", "cucumber",
                           "avocado"]),
}
DISH_NAMES = list(DISHES)
DISH_PHRASE = {"stir fry": "a stir fry", "soup": "a soup", "salad": "a salad", "fried fish": "fried fish",
               "pasta": "pasta", "baking": "a baked dish", "smoothie": "a smoothie", "tacos": "tacos",
               "rice bowl": "a rice bowl", "sandwich": "a sandwich"}
HEATED = {"pan", "pot"}

# ingredient kind -> ordered stages of a run
KIND_OF = {"vegetable": "solid", "fruit": "solid", "protein": "solid", "dairy": "solid", "bread": "solid",
           "citrus": "citrus", "liquid": "liquid", "dry": "dry"}
STAGES = {"solid": ["fetch", "cut", "add", "stir", "finish"], "citrus": ["fetch", "cut", "squeeze"],
          "liquid": ["fetch", "pour", "stir"], "dry": ["fetch", "pour", "stir", "finish"]}
FRIDGE_ITEMS = {"milk", "cream", "butter", "cheese", "egg", "fish", "chicken", "beef", "pork", "shrimp", "tofu",
                "bacon", "lettuce", "spinach", "celery", "cucumber", "dough", "broth", "mushroom", "lemon", "lime",
                "orange", "mango", "strawberry", "tomato", "carrot", "cabbage", "zucchini", "bell pepper", "apple"}


def prep_for(place: str) -> str:
    return "in" if place in IN_PLACES else "on"


# ---------------------------------------------------------------------------------------------------------------
# action grammar

def step_text(step) -> str:
    verb, obj, prep, place = step
    return f"{verb} {obj}" + (f" {prep} {place}" if prep else "")


def actions_text(steps) -> str:
    return ", ".join(step_text(s) for s in steps)


_OBJ_ALT = "|".join(re.escape(o) for o in sorted(set(OBJECTS), key=lambda t: (-len(t), t)))
_PLACE_ALT = "|".join(re.escape(p) for p in sorted(set(PLACES + TOOLS), key=lambda t: (-len(t), t)))
_VERB_ALT = "|".join(re.escape(v) for v in sorted(VERBS, key=lambda t: (-len(t), t)))
_STEP_RE = re.compile(rf"^({_VERB_ALT}) ({_OBJ_ALT})(?: ({'|'.join(PREPOSITIONS)}) ({_PLACE_ALT}))?$")


def parse_actions(text: str) -> list[tuple]:
    """'pick fish, place fish on paper towel' -> [('Pick','fish',None,None), ('Place','fish','on','paper towel')]."""
    out = []
    for part in text.split(", "):
        m = _STEP_RE.match(part)
        if not m:
            raise ValueError(f"not a valid micro step: {part!r} (in {text!r})")
        out.append((PRIMITIVES[m.group(1)], m.group(2), m.group(3), m.group(4)))
    if not 1 <= len(out) <= 4:
        raise ValueError(f"{len(out)} steps in {text!r}")
    return out


def _choice(rng, items):
    return items[int(rng.integers(len(items)))]


def stage_steps(rng, stage: str, x: str, vessel: str) -> list[tuple]:
    """Micro steps of one clip doing `stage` on ingredient x with the dish's vessel."""
    into_v = ("into" if vessel in IN_PLACES else "on", vessel)
    if stage == "fetch":
        opts = [[("pick", x, "from", "counter"), ("place", x, "on", "cutting board")],
                [("pick", x, "from", "counter")]]
        if x in FRIDGE_ITEMS:
            opts += [[("open", "fridge", None, None), ("pick", x, "from", "fridge"), ("close", "fridge", None, None)],
                     [("open", "fridge", None, None), ("pick", x, "from", "fridge")]]
        if CATEGORY[x] in ("vegetable", "fruit", "citrus"):
            opts.append([("pick", x, "from", "sink"), ("place", x, "in", "colander")])
        return _choice(rng, opts)
    if stage == "cut":
        return _choice(rng, [[("pick", "knife", "from", "counter"), ("cut", x, "with", "knife"),
                              ("place", "knife", "on", "counter")],
                             [("cut", x, "on", "cutting board")],
                             [("cut", x, "with", "knife")],
                             [("pick", x, "from", "cutting board"), ("cut", x, "with", "knife")]])
    if stage == "add":
        return _choice(rng, [[("pick", x, "from", "cutting board"), ("place", x, prep_for(vessel), vessel)],
                             [("place", x, prep_for(vessel), vessel)],
                             [("pick", x, "from", "bowl"), ("place", x, prep_for(vessel), vessel)],
                             [("scoop", x, "from", "cutting board"), ("place", x, prep_for(vessel), vessel)]])
    if stage == "stir":
        v = vessel if vessel in IN_PLACES else "bowl"
        return _choice(rng, [[("stir", x, "in", v)],
                             [("pick", "spoon", "from", "counter"), ("stir", x, "in", v),
                              ("place", "spoon", "on", "counter")],
                             [("pick", "spatula", "from", "counter"), ("stir", x, "in", v)]])
    if stage == "finish":
        if vessel in HEATED:
            return _choice(rng, [[("turn off", "stove", None, None), ("pick", x, "from", vessel),
                                  ("place", x, "on", "plate")],
                                 [("pick", x, "from", vessel), ("place", x, "on", "paper towel")],
                                 [("scoop", x, "from", vessel), ("place", x, "in", "bowl")],
                                 [("pick", "ladle", "from", "counter"), ("scoop", x, "from", vessel),
                                  ("place", x, "in", "bowl"), ("place", "ladle", "on", "counter")]])
        return _choice(rng, [[("pick", x, "from", vessel), ("place", x, "on", "plate")],
                             [("scoop", x, "from", vessel), ("place", x, "in", "bowl")]])
    if stage == "pour":
        return _choice(rng, [[("pour", x, *into_v)],
                             [("pick", x, "from", "counter"), ("pour", x, *into_v), ("place", x, "on", "counter")],
                             [("scoop", x, *into_v)] if CATEGORY[x] == "dry" else [("pour", x, "into", "bowl")]])
    if stage == "squeeze":
        return _choice(rng, [[("squeeze", x, "over", vessel)],
                             [("pick", x, "from", "cutting board"), ("squeeze", x, "over", vessel)]])
    raise ValueError(stage)


def utility_steps(rng, vessel: str) -> list[tuple]:
    """A clip without a focus ingredient (heating, cleaning, oven, blender)."""
    opts = [[("pick", "sponge", "from", "sink"), ("wipe", "counter", None, None)],
            [("wipe", "cutting board", None, None)]]
    if vessel in HEATED:
        opts += [[("turn on", "stove", None, None), ("place", vessel, "on", "stove")],
                 [("turn on", "stove", None, None)]]
    if vessel == "tray":
        opts += [[("open", "oven", None, None), ("place", "tray", "in", "oven"), ("close", "oven", None, None)]]
    if vessel == "blender":
        opts += [[("turn on", "blender", None, None), ("turn off", "blender", None, None)]]
    return _choice(rng, opts)


# ---------------------------------------------------------------------------------------------------------------
# natural-language text: confirmation sentences, descriptions, subtitles

def _np(o: str) -> str:
    return f"the {o}"


def _phrase(rng, step, prev_obj) -> str:
    verb, obj, prep, place = step
    o = "it" if obj == prev_obj else _np(obj)
    p = _np(place) if place else ""
    if verb == "pick":
        if place == "fridge":
            return _choice(rng, [f"take {o} out of the fridge", f"get {o} from the fridge"])
        return _choice(rng, [f"pick up {o}" + (f" from {p}" if p else ""), f"take {o}" + (f" from {p}" if p else ""),
                             f"grab {o}"])
    if verb == "place":
        return _choice(rng, [f"put {o} {prep} {p}", f"place {o} {prep} {p}"]).replace(" into ", " in ")
    if verb == "pour":
        return _choice(rng, [f"pour {o} {prep} {p}", f"add {o} to {p}"])
    if verb == "stir":
        return _choice(rng, [f"stir {o} in {p}", f"give {o} a stir", f"mix {o} in {p}"])
    if verb == "cut":
        return _choice(rng, [f"cut {o}" + (f" with {p}" if prep == "with" else f" on {p}"), f"chop {o}",
                             f"slice {o}"])
    if verb == "scoop":
        return _choice(rng, [f"scoop {o} {prep} {p}", f"spoon {o} {'out of' if prep == 'from' else 'into'} {p}"])
    if verb == "squeeze":
        return f"squeeze {o} over {p}"
    if verb == "turn on":
        return _choice(rng, [f"turn on {o}", f"switch on {o}"])
    if verb == "turn off":
        return _choice(rng, [f"turn off {o}", f"switch off {o}"])
    if verb == "wipe":
        return _choice(rng, [f"wipe {o}", f"clean {o}"])
    if verb in ("open", "close"):
        return f"{verb} {o}"
    raise ValueError(verb)


def confirmation_sentence(rng, steps) -> str:
    phrases, prev = [], None
    for s in steps:
        phrases.append(_phrase(rng, s, prev))
        prev = s[1]
    body = phrases[0] if len(phrases) == 1 else ", ".join(phrases[:-1]) + " and " + phrases[-1]
    prefix = _choice(rng, ["I will ", "I'm going to ", "Let me ", "Next, I will ", "Shall I ", "Now I will "])
    return prefix + body + ("?" if prefix.startswith("Shall") else ".")


_THIRD = {"open": "opens", "close": "closes", "pick": "picks up", "place": "places", "pour": "pours",
          "stir": "stirs", "turn on": "turns on", "turn off": "turns off", "wipe": "wipes", "cut": "cuts",
          "scoop": "scoops", "squeeze": "squeezes"}


_BASE = {"pick": "pick up"}


def _desc_clause(step, obj, third: bool = True) -> str:
    verb, _, prep, place = step
    v = _THIRD[verb] if third else _BASE.get(verb, verb)
    tail = f" {prep} the {place}" if prep else ""
    return f"{v} the {obj}{tail}"


def description_text(rng, steps, focus, shown_obj, dish: str) -> str:
    """VideoLLaMA3 stand-in: names `shown_obj` where the focus ingredient is (None = generic, no object)."""
    if focus is not None and shown_obj is None:
        s = _choice(rng, ["A person is preparing food in the kitchen.", "Someone is cooking at the counter.",
                          "A person is working with ingredients in a home kitchen."])
    else:
        main = [s for s in steps if s[1] == focus and s[0] != "pick"] or [s for s in steps if s[1] == focus] or steps
        st = main[0]
        obj = shown_obj if st[1] == focus else st[1]
        s = "A person " + _desc_clause(st, obj) + "."
        rest = [t for t in steps[steps.index(st) + 1:] if t[0] != st[0]]
        if rest and rng.random() < 0.5:
            t = rest[0]
            s += " Then they " + _desc_clause(t, shown_obj if t[1] == focus else t[1], third=False) + "."
    if rng.random() < 0.4:
        s += _choice(rng, [f" The video shows {DISH_PHRASE[dish]} being prepared in a home kitchen.",
                           " The scene takes place in a bright kitchen.",
                           f" The cook seems to be making {DISH_PHRASE[dish]}."])
    return s


CATEGORY_WORDS = {"vegetable": ["the veggies", "them", "these"], "fruit": ["the fruit", "it", "this"],
                  "citrus": ["it", "this one"], "protein": ["the meat", "it", "them"], "dairy": ["that", "it"],
                  "liquid": ["some of that", "a little bit of this"], "dry": ["that", "some of it"],
                  "bread": ["it", "this"]}
SUB_TEMPLATES = {
    "cut": ["now we're going to cut {x}", "just chop up {x} like this", "slice {x} nice and thin",
            "cut {x} into small pieces"],
    "place": ["then put {x} in there", "add {x} to the {p}", "in goes {x}", "put {x} on the {p}"],
    "pick": ["grab {x}", "take {x} out", "first get {x}", "take {x} out and let it drain"],
    "stir": ["give {x} a good stir", "keep stirring {x}", "mix {x} around"],
    "pour": ["pour in {x}", "add {x}", "a little bit of {x} goes in"],
    "scoop": ["scoop out {x}", "scoop {x} in"],
    "squeeze": ["squeeze {x} over it", "a squeeze of {x}"],
}
SUB_UTILITY = {"turn on": ["turn on the {o}", "let's get the {o} going"], "turn off": ["turn off the {o}"],
               "wipe": ["let me clean up a bit", "wipe the {o} down"], "open": ["open the {o}", "preheat the oven"],
               "close": ["close the {o}"], "place": ["put the {o} on"], "pick": ["grab the {o}"]}
SUB_FILLERS_PRE = ["", "", "okay so ", "alright ", "now ", "um "]
SUB_FILLERS_POST = ["", "", " like that", " you know", " just like this", " and that's it"]
UNRELATED = ["don't forget to subscribe to my channel", "what weight? probably about 280. wow. and i've had a",
             "my kids absolutely love this one", "it's been such a long day today", "thanks for watching guys",
             "i bought this at the market last week", "the weather is really nice today",
             "let me know in the comments what you think", "my mom used to make this every sunday",
             "sorry about the noise in the background"]
FOREIGN = ["ahora vamos a cortar esto", "muy bien, así se hace", "un poco más de sal", "esto está delicioso",
           "y ahora lo mezclamos todo", "lo dejamos reposar un momento", "これを切ります", "よく混ぜてください",
           "次に鍋に入れます", "おいしそうですね", "少し待ちます"]
MUSIC = ["[music]", "[Music]", "[music] [applause]", "[Music] [Music]"]
SUB_REGIMES = {  # video regime -> (probability, per-clip kind distribution)
    "narrated": (0.55, {"exact": 0.55, "paraphrase": 0.25, "unrelated": 0.12, "absent": 0.08}),
    "music": (0.15, {"music": 0.7, "absent": 0.3}),
    "foreign": (0.12, {"foreign": 0.8, "music": 0.1, "absent": 0.1}),
    "silent": (0.18, {"absent": 0.9, "music": 0.1}),
}


def _pick_dist(rng, dist: dict) -> str:
    keys = list(dist)
    p = np.array([dist[k] for k in keys], dtype=np.float64)
    return keys[int(rng.choice(len(keys), p=p / p.sum()))]


def subtitle_text(rng, kind: str, steps, focus) -> str:
    if kind == "absent":
        return ""
    if kind == "music":
        return _choice(rng, MUSIC)
    if kind == "unrelated":
        return _choice(rng, UNRELATED)
    if kind == "foreign":
        return _choice(rng, FOREIGN)
    pre, post = _choice(rng, SUB_FILLERS_PRE), _choice(rng, SUB_FILLERS_POST)
    if focus is None:
        st = steps[0]
        t = _choice(rng, SUB_UTILITY.get(st[0], ["okay"]))
        return pre + t.format(o=st[1]) + post
    fs = [s for s in steps if s[1] == focus]
    st = _choice(rng, [s for s in fs if s[0] != "pick"] or fs)
    x = _np(focus) if kind == "exact" else _choice(rng, CATEGORY_WORDS[CATEGORY[focus]])
    p = st[3] or "pan"
    return pre + _choice(rng, SUB_TEMPLATES[st[0]]).format(x=x, p=p) + post


_WORD_RE = re.compile(r"\w+(?:'\w+)?")


def subtitle_words(text: str) -> list[str]:
    return _WORD_RE.findall(text.lower())


# ---------------------------------------------------------------------------------------------------------------
# latent feature model

class FeatureSpace:
    """Fixed seeded embeddings (latent) and projections (latent -> modality width) of one dataset seed."""

    def __init__(self, seed: int):
        self.seed = seed
        rng = np.random.default_rng([seed, 1])

        def table(names):
            e = rng.standard_normal((len(names), LATENT))
            e /= np.linalg.norm(e, axis=1, keepdims=True)
            return {n: e[i] for i, n in enumerate(names)}

        self.verb = table(VERBS)
        self.obj = table(sorted(set(OBJECTS)))
        self.place = table(PLACES + TOOLS)
        self.dish = table(DISH_NAMES)
        self.proj = {m: rng.standard_normal((LATENT, DIMS[m])).astype(np.float64) * 0.55
                     for m in ("video", "image", "audio")}
        self.bias = {m: rng.standard_normal(DIMS[m]) * 0.2 for m in ("video", "image", "audio")}
        self.cat = {c: rng.standard_normal(DIMS["subtitle"]) for c in INGREDIENTS}
        self._words: dict[str, np.ndarray] = {}

    def word(self, w: str) -> np.ndarray:
        """GloVe stand-in: per-word seeded vector (per-dim std 0.4); an ingredient's words lie near its category."""
        v = self._words.get(w)
        if v is None:
            g = np.random.default_rng([self.seed, 2, zlib.crc32(w.encode("utf-8"))]).standard_normal(DIMS["subtitle"])
            cats = {CATEGORY[x] for x in CATEGORY if w in x.split()}
            if len(cats) == 1:
                g = 0.995 * self.cat[cats.pop()] + 0.1 * g
            v = 0.4 * g
            self._words[w] = v
        return v


# weights of the latent components per modality: (verb, step object, place, focus object, dish)
MOD_WEIGHTS = {"video": (1.2, 0.7, 0.7, 0.8, 0.5), "image": (0.6, 0.8, 0.8, 1.1, 0.6),
               "audio": (1.0, 0.3, 0.3, 0.0, 0.5)}
FRAME_NOISE, CLIP_NOISE, OUT_NOISE, WORD_NOISE = 0.35, 0.3, 0.3, 0.5
AMBIG = {"confuser": 0.8, "weak": 0.35}


def clip_features(fs: FeatureSpace, rng, steps, focus, obj_vec, dish, tv, ta, sub_words):
    """obj_vec: the clip's focus-object latent (clear or ambiguous mixture), zeros when no focus."""
    out = {}
    clip_noise = rng.standard_normal(LATENT) * (CLIP_NOISE / np.sqrt(LATENT))
    for m, t in (("video", tv), ("image", tv), ("audio", ta)):
        wv, wo, wp, wf, wd = MOD_WEIGHTS[m]
        lat = np.zeros((t, LATENT))
        for j in range(t):
            s = steps[min(j * len(steps) // t, len(steps) - 1)]
            v = wv * fs.verb[s[0]] + wd * fs.dish[dish] + wf * obj_vec + clip_noise
            if s[1] != focus:
                v = v + wo * fs.obj[s[1]]
            if s[3]:
                v = v + wp * fs.place[s[3]]
            lat[j] = v
        lat += rng.standard_normal(lat.shape) * (FRAME_NOISE / np.sqrt(LATENT))
        x = lat @ fs.proj[m] + fs.bias[m] + rng.standard_normal((t, DIMS[m])) * OUT_NOISE
        out[m] = x.astype(np.float32)
    if sub_words:
        w = np.stack([fs.word(wd_) for wd_ in sub_words])
        out["subtitle"] = (w + rng.standard_normal(w.shape) * WORD_NOISE).astype(np.float32)
    return out


# ---------------------------------------------------------------------------------------------------------------
# recipes

def make_recipe(rng) -> tuple[str, list]:
    """-> dish, list of clips (steps, focus or None)."""
    dish = _choice(rng, DISH_NAMES)
    vessel, pool = DISHES[dish]
    n = int(rng.integers(5, 11))
    order = [pool[i] for i in rng.permutation(len(pool))]
    clips, k = [], 0
    while len(clips) < n:
        if rng.random() < 0.15 or k >= len(order):
            clips.append((utility_steps(rng, vessel), None))
            continue
        x = order[k]
        k += 1
        stages = STAGES[KIND_OF[CATEGORY[x]]]
        if vessel in ("plate", "tray"):  # nothing is stirred or taken out of a plate / tray
            stages = [st for st in stages if st not in ("stir", "finish")]
        length = min(len(stages), int(rng.choice([1, 2, 3, 4], p=[0.15, 0.35, 0.3, 0.2])), n - len(clips))
        start = int(rng.integers(0, len(stages) - length + 1))
        for st in stages[start:start + length]:
            clips.append((stage_steps(rng, st, x, vessel), x))
    return dish, clips


def _confusers(rng, x: str, dish: str) -> tuple[str, str, str]:
    """(confuser, distractor, distractor) for an ambiguous clip of x: confuser mostly of x's category, distractors
    of x's kind (solid / liquid / dry / citrus) from the dish's pool when possible, so neither the action nor the
    dish tells x apart from the distractors."""
    kind = KIND_OF[CATEGORY[x]]
    same_cat = [y for y in CATEGORY if CATEGORY[y] == CATEGORY[x] and y != x]
    same_kind = [y for y in CATEGORY if KIND_OF[CATEGORY[y]] == kind and y != x]
    conf = _choice(rng, same_cat) if same_cat and rng.random() < 0.7 else _choice(rng, same_kind)
    rest = [y for y in DISHES[dish][1] if y not in (x, conf) and KIND_OF[CATEGORY[y]] == kind]
    if len(rest) < 2:
        rest = [y for y in same_kind if y != conf]
    if len(rest) < 2:
        rest = [y for y in CATEGORY if y not in (x, conf)]
    i, j = rng.choice(len(rest), size=2, replace=False)
    return conf, rest[int(i)], rest[int(j)]


def make_video(fs: FeatureSpace, seed: int, index: int):
    rng = np.random.default_rng([seed, 3, index])
    dish, clips = make_recipe(rng)
    regime = _pick_dist(rng, {k: v[0] for k, v in SUB_REGIMES.items()})
    n = len(clips)
    ambiguous = [x is not None and rng.random() < 0.45 for _, x in clips]
    tensors, anns, metas = {}, [], []
    t = round(float(rng.uniform(0.0, 8.0)), 1)
    for i, (steps, x) in enumerate(clips):
        dur = float(rng.uniform(8.0, 30.0))
        seg = [round(t, 1), round(t + dur, 1)]
        t = seg[1] + float(rng.uniform(0.5, 12.0))
        tv = int(np.clip(round(dur / 4), 4, 8))
        ta = int(np.clip(round(dur / 5), 2, 6))
        conf = None
        if x is None:
            obj_vec = np.zeros(LATENT)
        elif ambiguous[i]:
            conf, d1, d2 = _confusers(rng, x, dish)
            obj_vec = AMBIG["confuser"] * fs.obj[conf] + AMBIG["weak"] * (fs.obj[x] + fs.obj[d1] + fs.obj[d2])
        else:
            obj_vec = fs.obj[x]
        # subtitle
        kind = _pick_dist(rng, SUB_REGIMES[regime][1])
        sub = subtitle_text(rng, kind, steps, x)
        # description (VideoLLaMA3 stand-in)
        if x is None:
            shown, dkind = None, "none"
        else:
            r = rng.random()
            p_wrong = 0.3 if ambiguous[i] else 0.08
            if r < 0.08:
                shown, dkind = None, "generic"
            elif r < 0.08 + p_wrong:
                wrong = conf if conf is not None and rng.random() < 0.8 else _confusers(rng, x, dish)[0]
                shown, dkind = wrong, "wrong"
            else:
                shown, dkind = x, "correct"
        desc = description_text(rng, steps, x, shown, dish)
        feats = clip_features(fs, rng, steps, x, obj_vec, dish, tv, ta, subtitle_words(sub))
        for m, a in feats.items():
            tensors[f"clip.{i}.{m}"] = a
        anns.append({"id": i, "segment": seg, "subtitle": sub, "description": desc,
                     "actions": actions_text(steps), "sentence": confirmation_sentence(rng, steps)})
        metas.append({"focus": x, "category": CATEGORY.get(x), "ambiguous": bool(ambiguous[i]), "confuser": conf,
                      "subtitle_kind": kind, "subtitle_names_object": bool(x is not None and kind == "exact"),
                      "description_kind": dkind, "description_object": shown})
    for i, (_, x) in enumerate(clips):  # clear same-object neighbours
        metas[i]["clear_neighbours"] = [o for o in (-2, -1, 1, 2)
                                       if x is not None and 0 <= i + o < n and clips[i + o][1] == x
                                       and not ambiguous[i + o]]
    duration = round(t + float(rng.uniform(2.0, 15.0)), 1)
    return {"dish": dish, "regime": regime, "tensors": tensors, "annotations": anns, "meta": metas,
            "duration": duration, "num_clips": n}


# ---------------------------------------------------------------------------------------------------------------
# writing / loading

def _split_sizes(n: int) -> tuple[int, int, int]:
    nv = max(1, round(n * SPLIT_FRACTIONS[1])) if n >= 3 else 0
    nt = max(1, round(n * SPLIT_FRACTIONS[2])) if n >= 3 else 0
    return n - nv - nt, nv, nt


def _dump(obj) -> str:
    return json.dumps(obj, indent=1, ensure_ascii=False) + "\n"


def generate(out_dir, seed: int = 0, preset: str = "small", num_videos: int | None = None,
             verbose: bool = True) -> dict:
    """Write the benchmark into out_dir (created; existing kitchen files are overwritten). Returns a summary."""
    import torch

    from .safetensors_io import save_file_deterministic

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    n = num_videos if num_videos is not None else PRESETS[preset]
    fs = FeatureSpace(seed)
    ids = [f"kitchen{seed:02d}-{i:04d}" for i in range(n)]
    ntr, nva, nte = _split_sizes(n)
    splits = {"train": ids[:ntr], "validation": ids[ntr:ntr + nva], "test": ids[ntr + nva:]}
    meta_all, corpus = {}, []
    train = set(splits["train"])
    t0 = time.time()
    for i, vid in enumerate(ids):
        v = make_video(fs, seed, i)
        save_file_deterministic({k: torch.from_numpy(a) for k, a in v["tensors"].items()}, out / f"{vid}.safetensors",
                                {"num_clips": str(v["num_clips"]), "format": FEATURES_FORMAT})
        (out / f"{vid}.json").write_text(_dump({"video_id": vid, "duration": v["duration"],
                                                "annotations": v["annotations"]}), encoding="utf-8")
        meta_all[vid] = {"dish": v["dish"], "subtitle_regime": v["regime"], "clips": v["meta"]}
        if vid in train:
            for a in v["annotations"]:
                corpus += [a["actions"], a["sentence"], a["description"]] + ([a["subtitle"]] if a["subtitle"] else [])
        if verbose and (i + 1) % 100 == 0:
            print(f"  {i + 1}/{n} videos ({time.time() - t0:.1f}s)", flush=True)
    (out / "splits.json").write_text(_dump(splits), encoding="utf-8")
    (out / "corpus.txt").write_text("\n".join(corpus) + "\n", encoding="utf-8")
    (out / "kitchen_meta.json").write_text(_dump({"generator": GENERATOR_VERSION, "seed": seed, "num_videos": n,
                                                  "videos": meta_all}), encoding="utf-8")
    return {"videos": n, "splits": {k: len(v) for k, v in splits.items()}, "seconds": time.time() - t0}


def load_meta(data_dir) -> dict:
    return json.loads((Path(data_dir) / "kitchen_meta.json").read_text(encoding="utf-8"))["videos"]


def load_split(data_dir, split: str) -> list[dict]:
    """Videos of `split` ("train" | "validation" | "test"): features as float32 numpy arrays per clip per modality
    ("subtitle" is None when the clip has no subtitle tensor), sidecar annotations, and the latent per-clip truth."""
    from safetensors import safe_open

    d = Path(data_dir)
    ids = json.loads((d / "splits.json").read_text(encoding="utf-8"))[split]
    meta = load_meta(d) if (d / "kitchen_meta.json").exists() else {}
    videos = []
    for vid in ids:
        side = json.loads((d / f"{vid}.json").read_text(encoding="utf-8"))
        clips = []
        with safe_open(str(d / f"{vid}.safetensors"), "np") as f:
            md = f.metadata() or {}
            if md.get("format") != FEATURES_FORMAT:
                raise ValueError(f"{vid}: format {md.get('format')!r}")
            keys = set(f.keys())
            for i in range(int(md["num_clips"])):
                c = {m: (f.get_tensor(f"clip.{i}.{m}").astype(np.float32) if f"clip.{i}.{m}" in keys else None)
                     for m in ("video", "image", "audio", "subtitle")}
                clips.append(c)
        videos.append({"video_id": vid, "duration": side["duration"], "annotations": side["annotations"],
                       "clips": clips, "meta": meta.get(vid, {}).get("clips")})
    return videos


# ---------------------------------------------------------------------------------------------------------------
# self-check and statistics

def _dir_digest(d: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(d.iterdir())}


def _du(d: Path) -> int:
    return sum(p.stat().st_size for p in d.iterdir())


def statistics(data_dir, seed: int = 0) -> dict:
    d = Path(data_dir)
    meta = load_meta(d)
    splits = json.loads((d / "splits.json").read_text(encoding="utf-8"))
    clips = [(vid, c) for vid in meta for c in meta[vid]["clips"]]
    nc = len(clips)
    focus = [c for _, c in clips if c["focus"] is not None]
    amb = [c for c in focus if c["ambiguous"]]
    ctx1 = [c for c in amb if any(abs(o) == 1 for o in c["clear_neighbours"])]
    ctx2 = [c for c in amb if c["clear_neighbours"]]
    left_only_miss = [c for c in amb if c["clear_neighbours"] and not any(o < 0 for o in c["clear_neighbours"])]
    sub_ok = [c for c in amb if c["subtitle_names_object"]]
    desc_ok = [c for c in amb if c["description_kind"] == "correct"]
    text_ok = [c for c in amb if c["subtitle_names_object"] or c["description_kind"] == "correct"]
    any_ok = [c for c in amb if c["subtitle_names_object"] or c["description_kind"] == "correct"
              or c["clear_neighbours"]]
    ctx_not_text = [c for c in amb if c["clear_neighbours"] and not (c["subtitle_names_object"]
                                                                      or c["description_kind"] == "correct")]
    text_not_ctx = [c for c in amb if not c["clear_neighbours"] and (c["subtitle_names_object"]
                                                                      or c["description_kind"] == "correct")]
    kinds = {}
    for _, c in clips:
        kinds[c["subtitle_kind"]] = kinds.get(c["subtitle_kind"], 0) + 1
    dk = {}
    for c in focus:
        dk[c["description_kind"]] = dk.get(c["description_kind"], 0) + 1
    steps, phrases = [], set()
    for vid in meta:
        side = json.loads((d / f"{vid}.json").read_text(encoding="utf-8"))
        for a in side["annotations"]:
            p = parse_actions(a["actions"])
            steps.append(len(p))
            phrases.update(a["actions"].split(", "))

    def fr(a, b):
        return round(len(a) / max(1, len(b)), 3) if isinstance(a, list) else round(a / max(1, b), 3)

    # subtitle-feature identity: nearest same-category word vector for exact-subtitle object words
    fs = FeatureSpace(seed)
    hits = tot = 0
    for vid in list(meta)[:200]:
        side = json.loads((d / f"{vid}.json").read_text(encoding="utf-8"))
        from safetensors import safe_open
        with safe_open(str(d / f"{vid}.safetensors"), "np") as f:
            for i, c in enumerate(meta[vid]["clips"]):
                if not c["subtitle_names_object"] or " " in c["focus"]:
                    continue
                words = subtitle_words(side["annotations"][i]["subtitle"])
                if c["focus"] not in words:
                    continue
                vec = f.get_tensor(f"clip.{i}.subtitle")[words.index(c["focus"])]
                cands = [y for y in CATEGORY if " " not in y]
                best = min(cands, key=lambda y: float(np.sum((fs.word(y) - vec) ** 2)))
                hits += best == c["focus"]
                tot += 1
    return {
        "videos": len(meta), "splits": {k: len(v) for k, v in splits.items()}, "clips": nc,
        "clips_per_video": round(nc / max(1, len(meta)), 2),
        "steps_per_clip": {k: steps.count(k) for k in (1, 2, 3, 4)},
        "unique_action_phrases": len(phrases),
        "focus_clip_fraction": fr(focus, clips),
        "ambiguous_fraction_of_clips": fr(amb, clips),
        "ambiguous_fraction_of_focus_clips": fr(amb, focus),
        "ambiguous_in_clip_but_visible_in_context_pm1_fraction_of_clips": fr(ctx1, clips),
        "ambiguous_in_clip_but_visible_in_context_pm2_fraction_of_clips": fr(ctx2, clips),
        "of_ambiguous": {"visible_in_context_pm1": fr(ctx1, amb), "visible_in_context_pm2": fr(ctx2, amb),
                         "visible_only_on_right_pm2": fr(left_only_miss, amb),
                         "subtitle_names_object": fr(sub_ok, amb), "description_correct": fr(desc_ok, amb),
                         "subtitle_or_description": fr(text_ok, amb),
                         "context_or_subtitle_or_description": fr(any_ok, amb),
                         "context_only (text fails)": fr(ctx_not_text, amb),
                         "text_only (context fails)": fr(text_not_ctx, amb)},
        "subtitle_kind_rates": {k: fr(v, nc) for k, v in sorted(kinds.items())},
        "subtitle_valid_rate (exact+paraphrase)": fr(kinds.get("exact", 0) + kinds.get("paraphrase", 0), nc),
        "subtitle_names_object_rate_of_focus_clips": fr([c for c in focus if c["subtitle_names_object"]], focus),
        "description_kind_rates_of_focus_clips": {k: fr(v, len(focus)) for k, v in sorted(dk.items())},
        "description_error_rate_of_focus_clips": fr(dk.get("wrong", 0), len(focus)),
        "subtitle_feature_object_word_nn_accuracy": fr(hits, tot),
    }


PROBE_SPECS = [("0", []), ("-1,0", []), ("-2,-1,0", []), ("-1,0,+1", []), ("-2,-1,0,+1,+2", []),
               ("0", ["subtitle"]), ("0", ["description"]), ("0", ["subtitle", "description"]),
               ("-2,-1,0", ["subtitle", "description"]), ("-2,-1,0,+1,+2", ["subtitle", "description"])]


def probe(data_dir, specs=PROBE_SPECS) -> list[dict]:
    """Achievability probe (not the paper's models): a linear ridge classifier of the focus ingredient from the
    mean-pooled image features of the clip (+ those of the context clips of the spec, concatenated, zeros off the
    video's edge) (+ bag-of-ingredient-names of the clip's subtitle / description). The ridge strength is picked
    on the validation split; accuracies are on the test split (all focus clips, and ambiguous ones only)."""
    d = Path(data_dir)
    names = sorted(CATEGORY)
    pats = [re.compile(rf"\b{re.escape(x)}\b") for x in names]
    data = {}
    for split in ("train", "validation", "test"):
        rows = []
        for v in load_split(d, split):
            feats = [c["image"].mean(0) for c in v["clips"]]
            for i, (a, m) in enumerate(zip(v["annotations"], v["meta"])):
                rows.append((feats, i, a, m))
        data[split] = rows
    mu = np.mean([r[0][r[1]] for r in data["train"]], axis=0)
    sd = np.std([r[0][r[1]] for r in data["train"]], axis=0) + 1e-6

    def design(rows, offsets, sources):
        out = []
        for feats, i, a, _ in rows:
            parts = []
            for o in offsets:
                j = i + o
                parts.append((feats[j] - mu) / sd if 0 <= j < len(feats) else np.zeros_like(mu))
            for src in ("subtitle", "description"):
                if src in sources:
                    t = a[src].lower()
                    parts.append(np.array([4.0 if p.search(t) else 0.0 for p in pats]))
            out.append(np.concatenate(parts))
        return np.stack(out)

    def offsets_of(spec):
        offs = [int(t) for t in spec.split(",")]
        return [0] + [o for o in offs if o != 0]

    def focus_rows(rows):
        keep = [k for k, r in enumerate(rows) if r[3]["focus"] is not None]
        y = np.array([names.index(rows[k][3]["focus"]) for k in keep])
        amb = np.array([rows[k][3]["ambiguous"] for k in keep])
        return keep, y, amb

    ktr, ytr, _ = focus_rows(data["train"])
    kva, yva, _ = focus_rows(data["validation"])
    kte, yte, ate = focus_rows(data["test"])
    Y = np.eye(len(names))[ytr] - 1.0 / len(names)
    results = []
    for spec, sources in specs:
        offs = offsets_of(spec)
        Xtr = design(data["train"], offs, sources)[ktr]
        Xva = design(data["validation"], offs, sources)[kva]
        Xte = design(data["test"], offs, sources)[kte]
        K = Xtr @ Xtr.T
        best = None
        for lam in (1e1, 1e2, 1e3, 1e4):
            A = np.linalg.solve(K + lam * np.eye(len(K)), Y)
            acc = float(np.mean(np.argmax(Xva @ (Xtr.T @ A), 1) == yva))
            if best is None or acc > best[0]:
                best = (acc, lam, A)
        pred = np.argmax(Xte @ (Xtr.T @ best[2]), 1)
        results.append({"context": spec, "text": "+".join(sources) or "-", "lambda": best[1],
                        "test_object_acc": round(float(np.mean(pred == yte)), 3),
                        "test_object_acc_ambiguous": round(float(np.mean((pred == yte)[ate])), 3),
                        "test_object_acc_clear": round(float(np.mean((pred == yte)[~ate])), 3)})
    return results


def check(seed: int = 0, preset: str = "small", num_videos: int | None = None) -> int:
    ok = True
    with tempfile.TemporaryDirectory(prefix="kitchen-check-") as tmp:
        a, b = Path(tmp) / "a", Path(tmp) / "b"
        t0 = time.time()
        s = generate(a, seed, preset, num_videos, verbose=False)
        t1 = time.time()
        generate(b, seed, preset, num_videos, verbose=False)
        da, db = _dir_digest(a), _dir_digest(b)
        same = da == db
        print(f"determinism: {len(da)} files, byte-identical across two generations: {same}")
        ok &= same
        print(f"generation: {s['videos']} videos in {t1 - t0:.1f}s, {_du(a) / 1e6:.1f} MB")
        bad = 0
        for p in sorted(a.glob("*.json")):
            if p.name in ("splits.json", "kitchen_meta.json"):
                continue
            for ann in json.loads(p.read_text(encoding="utf-8"))["annotations"]:
                try:
                    parse_actions(ann["actions"])
                except ValueError as e:
                    bad += 1
                    if bad <= 5:
                        print("  grammar error:", e)
        print(f"grammar: every action string parses into the 12 primitives: {bad == 0} ({bad} bad)")
        ok &= bad == 0
        n_feat = 0
        for split in ("train", "validation", "test"):
            for v in load_split(a, split):
                assert len(v["clips"]) == len(v["annotations"]) and 5 <= len(v["clips"]) <= 10
                for c in v["clips"]:
                    assert c["video"].shape[1] == DIMS["video"] and 4 <= c["video"].shape[0] <= 8
                    assert c["image"].shape == (c["video"].shape[0], DIMS["image"])
                    assert c["audio"].shape[1] == DIMS["audio"] and 2 <= c["audio"].shape[0] <= 6
                    assert c["subtitle"] is None or c["subtitle"].shape[1] == DIMS["subtitle"]
                    assert all(np.isfinite(x).all() for x in c.values() if x is not None)
                    n_feat += 1
        print(f"format: {n_feat} clips load via load_split with the documented shapes, all finite")
        print(json.dumps(statistics(a, seed), indent=1, ensure_ascii=False))
    print("kitchen check:", "OK" if ok else "FAILED")
    return 0 if ok else 1


def cli_main(args) -> int:
    if args.check:
        return check(args.seed, args.preset, args.videos)
    if getattr(args, "probe", False):
        if args.out is None:
            print("kitchen --probe: --out DIR (an existing dataset) is required")
            return 2
        for r in probe(args.out):
            print(json.dumps(r))
        return 0
    if args.out is None:
        print("kitchen: --out DIR is required (or --check)")
        return 2
    out = Path(args.out)
    if out.exists() and any(out.iterdir()) and not (out / "kitchen_meta.json").exists():
        print(f"kitchen: {out} is not empty and not a kitchen dataset; refusing to write there")
        return 2
    if out.exists():
        shutil.rmtree(out)
    s = generate(out, args.seed, args.preset, args.videos)
    print(f"kitchen: {s['videos']} videos {s['splits']} -> {out.resolve()} in {s['seconds']:.1f}s, "
          f"{_du(out) / 1e6:.1f} MB")
    return 0
