"""Hand-written caption templates for the text-motion corpus (`core.data.corpus`).

A caption is a subject, one verb phrase per concept and a connective pattern:

    "{S} {a}, then {b}."  +  "someone"  +  "walk forward", "turn sharply to the {side}"
    ->  "Someone walks forward, then turns sharply to the left."

Verb phrases are written in the base form with every verb to inflect in angle brackets
("<spin> and <kick> with the {side} leg"), so one phrase serves as a finite verb
("spins and kicks ...") and as a gerund ("after spinning and kicking ..."): that is what lets
any phrase be composed with any pattern. Side slots are filled per motion: {side} is
"left" / "right" (the turn direction, the kicking leg, ...), {rot} "clockwise" /
"counterclockwise"; a mirrored motion gets the other word, so the text always matches it.

Held-out templates: in every list (each concept's phrases, each arity's patterns) the last
ceil(n / 5) entries are used only by test captions (`held_out`); all lists have at least 5
entries, so at least 4 remain for training.
"""

from __future__ import annotations

import math
import re

# Subjects, lower case; {S} in a pattern is the capitalised form.
SUBJECTS: tuple[str, ...] = (
    "a person", "someone", "a man", "a woman", "the character", "a figure", "the person",
    "a human",
)

# Base verb -> (third person singular, gerund); every <verb> in a phrase must be listed.
VERB_FORMS: dict[str, tuple[str, str]] = {
    "bear": ("bears", "bearing"),
    "circle": ("circles", "circling"),
    "come": ("comes", "coming"),
    "crawl": ("crawls", "crawling"),
    "creep": ("creeps", "creeping"),
    "curve": ("curves", "curving"),
    "cut": ("cuts", "cutting"),
    "dance": ("dances", "dancing"),
    "dash": ("dashes", "dashing"),
    "deliver": ("delivers", "delivering"),
    "do": ("does", "doing"),
    "drift": ("drifts", "drifting"),
    "execute": ("executes", "executing"),
    "flip": ("flips", "flipping"),
    "follow": ("follows", "following"),
    "get": ("gets", "getting"),
    "go": ("goes", "going"),
    "groove": ("grooves", "grooving"),
    "hold": ("holds", "holding"),
    "hop": ("hops", "hopping"),
    "jump": ("jumps", "jumping"),
    "kick": ("kicks", "kicking"),
    "leap": ("leaps", "leaping"),
    "lift": ("lifts", "lifting"),
    "loop": ("loops", "looping"),
    "lunge": ("lunges", "lunging"),
    "make": ("makes", "making"),
    "move": ("moves", "moving"),
    "perform": ("performs", "performing"),
    "punch": ("punches", "punching"),
    "push": ("pushes", "pushing"),
    "race": ("races", "racing"),
    "remain": ("remains", "remaining"),
    "rise": ("rises", "rising"),
    "roll": ("rolls", "rolling"),
    "rotate": ("rotates", "rotating"),
    "run": ("runs", "running"),
    "somersault": ("somersaults", "somersaulting"),
    "spin": ("spins", "spinning"),
    "spring": ("springs", "springing"),
    "stand": ("stands", "standing"),
    "stay": ("stays", "staying"),
    "step": ("steps", "stepping"),
    "stride": ("strides", "striding"),
    "strike": ("strikes", "striking"),
    "stroll": ("strolls", "strolling"),
    "take": ("takes", "taking"),
    "throw": ("throws", "throwing"),
    "trace": ("traces", "tracing"),
    "tuck": ("tucks", "tucking"),
    "tumble": ("tumbles", "tumbling"),
    "turn": ("turns", "turning"),
    "twirl": ("twirls", "twirling"),
    "veer": ("veers", "veering"),
    "wait": ("waits", "waiting"),
    "walk": ("walks", "walking"),
    "wheel": ("wheels", "wheeling"),
    "whirl": ("whirls", "whirling"),
}

# Concept -> verb phrases. Wording only claims what the clips show (measured in corpus.py):
# the jump lands 1 m ahead, the kick foot rises to 1.3 m, the punch lunges forward, the
# spin kick leaves the ground, dance_a turns a full circle per 1.6 s cycle, dance_b stays put,
# the circle's radius is about half a metre, the run is 3.6x walking speed.
CONCEPT_PHRASES: dict[str, tuple[str, ...]] = {
    "walk": (
        "<walk> forward",
        "<walk> straight ahead",
        "<take> a few steps forward",
        "<walk> forward at a steady pace",
        "<move> forward on foot",
        "<stroll> ahead",
        "<walk> in a straight line",
        "<stride> forward steadily",
    ),
    "run": (
        "<run> forward",
        "<run> straight ahead",
        "<run> quickly forward",
        "<run> ahead at a fast pace",
        "<dash> forward",
        "<run> in a straight line",
        "<race> ahead",
    ),
    "stand": (
        "<stand> still",
        "<stay> in place",
        "<stand> without moving",
        "<remain> standing still",
        "<wait>, standing in place",
        "<stand> motionless",
        "<hold> still on the spot",
    ),
    "turn_gentle": (
        "<turn> slightly to the {side}",
        "<veer> {side}",
        "<make> a gentle {side} turn",
        "<curve> gently to the {side}",
        "<walk> and <turn> a little to the {side}",
        "<bear> {side} while walking",
        "<drift> to the {side} while walking",
    ),
    "turn_sharp": (
        "<turn> sharply to the {side}",
        "<make> a sharp {side} turn",
        "<turn> {side}",
        "<walk> and <turn> hard to the {side}",
        "<take> a sharp turn to the {side}",
        "<turn> quickly to the {side} while walking",
        "<cut> sharply to the {side}",
    ),
    "arc": (
        "<walk> in an arc to the {side}",
        "<walk> along a curve to the {side}",
        "<follow> a curved path to the {side}",
        "<walk> in a wide curve toward the {side}",
        "<curve> around to the {side} while walking",
        "<trace> an arc to the {side}",
        "<walk> a curving path that bends {side}",
    ),
    "circle": (
        "<walk> in a circle",
        "<walk> in a circle to the {side}",
        "<walk> around in a {rot} circle",
        "<circle> {rot}",
        "<walk> a full circle, turning {side}",
        "<go> around in a small circle to the {side}",
        "<loop> around to the {side}",
    ),
    "jump": (
        "<jump> forward",
        "<leap> forward",
        "<jump> ahead with both feet",
        "<do> a forward jump",
        "<hop> forward",
        "<perform> a broad jump",
        "<spring> forward",
    ),
    "kick": (
        "<kick> with the {side} leg",
        "<kick> with the {side} foot",
        "<do> a high kick with the {side} leg",
        "<deliver> a kick with the {side} leg",
        "<make> a {side}-legged kick",
        "<kick> high using the {side} leg",
        "<lift> the {side} leg into a kick",
    ),
    "punch": (
        "<punch> with the {side} hand",
        "<punch> with the {side} fist",
        "<step> forward and <punch> with the {side} hand",
        "<strike> with the {side} fist",
        "<deliver> a punch with the {side} arm",
        "<lunge> and <punch> with the {side} arm",
        "<throw> a {side}-handed punch",
    ),
    "spin": (
        "<spin> around",
        "<spin> around to the {side}",
        "<do> a full spin",
        "<spin> {rot}",
        "<twirl> around",
        "<turn> around in a spin",
        "<rotate> in a {rot} spin",
    ),
    "spinkick": (
        "<do> a spin kick",
        "<spin> and <kick> with the {side} leg",
        "<perform> a spinning kick",
        "<do> a jumping spin kick with the {side} leg",
        "<spin> around into a {side}-legged kick",
        "<execute> a spinning {side} kick",
        "<whirl> around and <kick>",
    ),
    "backflip": (
        "<do> a backflip",
        "<perform> a back flip",
        "<flip> backward",
        "<jump> and <flip> over backward",
        "<do> a backward somersault",
        "<execute> a backflip",
        "<somersault> backward",
    ),
    "cartwheel": (
        "<do> a cartwheel",
        "<do> a cartwheel to the {side}",
        "<perform> a cartwheel",
        "<turn> a cartwheel toward the {side}",
        "<do> a sideways cartwheel to the {side}",
        "<flip> sideways in a cartwheel",
        "<wheel> over to the {side} in a cartwheel",
    ),
    "crawl": (
        "<crawl> forward",
        "<crawl> on all fours",
        "<move> forward on all fours",
        "<crawl> along the ground",
        "<creep> forward on all fours",
        "<crawl> ahead low to the ground",
        "<go> forward in a crawl",
    ),
    "roll": (
        "<do> a forward roll",
        "<roll> forward",
        "<tumble> forward",
        "<perform> a forward roll",
        "<somersault> forward",
        "<roll> forward and <come> back up",
        "<tuck> and <roll> forward",
    ),
    "dance_a": (
        "<dance> while turning around",
        "<dance>, twirling to the {side}",
        "<do> a spinning dance",
        "<dance> and <spin> around",
        "<perform> a twirling dance",
        "<dance>, turning {rot}",
        "<groove> while spinning around",
    ),
    "dance_b": (
        "<dance> in place",
        "<do> a dance on the spot",
        "<dance>",
        "<perform> a dance without moving away",
        "<dance> on the spot",
        "<groove> in place",
        "<do> a little dance in place",
    ),
    "getup_facedown": (
        "<get> up from lying face down",
        "<stand> up from a face-down position",
        "<rise> from lying on the stomach",
        "<push> up off the ground and <stand> up",
        "<get> up off the floor from a prone position",
        "<get> to standing from lying on the belly",
        "<stand> up after lying face down",
    ),
    "getup_faceup": (
        "<get> up from lying on the back",
        "<stand> up from a face-up position",
        "<rise> from lying face up",
        "<get> up off the floor from lying on the back",
        "<come> up to standing from lying on the back",
        "<stand> up from lying supine",
        "<rise> to standing from a supine position",
    ),
}

# Suffixes for a skill played twice in a row (only added when the motion does repeat it).
REPEAT_SUFFIXES: tuple[str, ...] = (" twice", " two times", " twice in a row")

# Connective patterns per number of concepts. {S} / {s}: subject (capitalised / as is);
# {a}, {b}, {c}: the concepts' finite verb phrases in temporal order; {a_ing} ...: gerunds.
PATTERNS: dict[int, tuple[str, ...]] = {
    1: (
        "{S} {a}.",
        "{S} is {a_ing}.",
        "{S} can be seen {a_ing}.",
        "In this clip, {s} {a}.",
        "Here {s} {a}.",
        "We see {s} {a_ing}.",
    ),
    2: (
        "{S} {a}, then {b}.",
        "{S} first {a}, and then {b}.",
        "{S} {a} and then {b}.",
        "{S} {a} before {b_ing}.",
        "After {a_ing}, {s} {b}.",
        "{S} {b} after {a_ing}.",
        "{S} starts by {a_ing}, then {b}.",
        "{S} {a} and afterwards {b}.",
    ),
    3: (
        "{S} {a}, then {b}, and then {c}.",
        "{S} first {a}, then {b}, and finally {c}.",
        "{S} {a}, {b}, and then {c}.",
        "{S} starts by {a_ing}, then {b}, and ends by {c_ing}.",
        "After {a_ing}, {s} {b} and then {c}.",
        "{S} {a} and {b} before {c_ing}.",
        "{S} {a}, then {b} before finally {c_ing}.",
        "First {s} {a}, next {b}, and lastly {c}.",
    ),
}

SLOT_NAMES = ("a", "b", "c")
_VERB = re.compile(r"<([a-z]+)>")


def held_out(n: int) -> tuple[int, ...]:
    """Indices of the test-only entries of a template list of length n: the last ceil(n/5)."""
    return tuple(range(n - math.ceil(n / 5), n))


def trained(n: int) -> tuple[int, ...]:
    """Indices of the entries of a template list of length n that training captions use."""
    return tuple(range(n - math.ceil(n / 5)))


def inflect(phrase: str, gerund: bool) -> str:
    """The phrase with each <verb> in the third person singular or (gerund=True) -ing form."""
    return _VERB.sub(lambda m: VERB_FORMS[m.group(1)][int(gerund)], phrase)


def side_slots(side: str, ccw_side: str) -> dict[str, str]:
    """Words for a phrase's side slots: side is "left" / "right" ("" for side-free motions);
    ccw_side is the side value whose motion turns counterclockwise seen from above."""
    if not side:
        return {}
    return {"side": side, "rot": "counterclockwise" if side == ccw_side else "clockwise"}


def verb_phrase(concept: str, index: int, slots: dict[str, str], suffix: str = "") -> str:
    """Concept phrase `index` with its side slots filled and an optional suffix, still in
    base form with <verb> marks (inflect it with `inflect`)."""
    return CONCEPT_PHRASES[concept][index].format(**slots) + suffix


def render(pattern: int, subject: int, phrases: list[str]) -> str:
    """The caption for `phrases` (base-form verb phrases, one per concept, in order)."""
    text = PATTERNS[len(phrases)][pattern]
    words = {"s": SUBJECTS[subject], "S": SUBJECTS[subject][0].upper() + SUBJECTS[subject][1:]}
    for name, phrase in zip(SLOT_NAMES, phrases, strict=False):
        words[name] = inflect(phrase, gerund=False)
        words[f"{name}_ing"] = inflect(phrase, gerund=True)
    caption = text.format(**words)
    return caption[0].upper() + caption[1:]
