"""The instruction language of the semantic task families: what an instruction refers to, its text, its truth.

Owns

* the fixed vocabulary of the families: `COLOURS` (index i is the scene's `PORT_COLOURS[i]`), `SHAPES`,
  `MATERIALS` (this module's order: rubber, plastic, metal; `SCENE_MATERIAL_NAMES` names the matching
  `envs.scene.MATERIALS` entries, whose order differs), `FAMILIES`, `RELATIONS`, `COUNTERFACTUALS`;
* `Layout` (the ports of one scene: colour, shape, x position) and `sample_layout`;
* `PortDescription` and `Reference`, the data model of what an instruction refers to;
* `resolve` (a reference against a layout -> the port index it denotes, `ABSENT` or `AMBIGUOUS`: the
  ground truth of binding labels), `material_agrees` and `instruction_valid` (the abstain label);
* `render` / `instruction_text` (a reference -> text, from templates with paraphrases, drawn with a
  `numpy.random.Generator`), and `generate_instruction`, the scene-aware generator that picks a reference
  which is unambiguous in a layout (or a counterfactual of a stated kind) and renders it;
* the held-out design (`HELD_OUT_TARGETS`, the test-only templates and paraphrases, the `split` argument);
* a word-level tokenizer with a fixed vocabulary (`VOCABULARY`, `tokenize`, `tokenize_batch`, `detokenize`).

It must not import torch or JAX: numpy and the standard library only, so that the sweep, the data generator
and the robot can all use it. Nothing here samples without an explicit `numpy.random.Generator`; given the
generator's state every function is deterministic.

Geometry conventions. Ports sit on a line along +x; "left" is smaller x, as the overview camera sees them.
"Left of the red one" means the port directly next to the red port on its left (the neighbour, not any port
further left); "the second from the left" counts ports (or only the ports that match a named colour/shape,
"the second red port from the left") from the smallest x.

Shapes. 0 "square": the connector fits; 1 "wide": a large square hole, the connector goes in loosely; 2
"slot": a narrow rectangle, the connector does not fit; 3 "small": a small square hole, it does not fit. The
word "square" names shape 0 only (a wide or small hole is named by its size), so every attribute word in the
lexicon names exactly one colour, shape, material or relation.

Held-out design (what `split="test"` holds back from `split="train"`):

* Templates: per template group the last entries are test-only (`PLAIN_TEMPLATES`: 3 of 12,
  `MATERIAL_TEMPLATES`: 3 of 11, `RECOVERY_TEMPLATES`: 3 of 11). "train" draws only the train templates,
  "test" only the test-only ones, so no test text equals a train text.
* Paraphrases: each slot's synonym list has test-only entries (verbs "seat", "guide"; connector "pin"; port
  noun "receptacle"; shape "oversized", "elongated slot", "undersized"; materials "rubbery", "silicone
  rubber", "polymer", "aluminium"; one phrasing of each relation; two fixture warnings). "train" never uses
  them, "test" draws from train and test entries together.
* Target combinations: `HELD_OUT_TARGETS`, four (colour, shape) pairs, one per colour and per shape, two of
  them on fitting shapes (purple square, orange wide). Under "train" a held-out pair is never the target
  port and is never named (as target, anchor or wrong object); `generate_instruction` refuses a held-out
  target there. `sample_layout(split="train")` draws targets from the other pairs, `split="test"` draws
  only held-out targets. Distractor ports may carry a held-out pair in either split (vision sees them).
  The two axes are independent: a held-out-paraphrase split is `sample_layout(split="train")` with
  `generate_instruction(split="test")`.

Counterfactual kinds (Table 2). "wrong_object": the description names something no port is (a colour or a
shape absent from the scene where one exists, else an absent colour/shape pair): `resolve` gives `ABSENT`.
"contradictory": either the named material is not the part's (the port resolves to the true target), or
each named colour and shape is in the scene but no port has them together (`ABSENT`; the pair keeps the
target's own colour or shape where it can). "different_target": a valid, unambiguous reference to another
port of the same layout ("same geometry, different instruction"). A shuffled instruction is another trial's
text: the sweep does that.

Size of the language. One reference has about 10^3 train texts ("the blue port": 972) to more than 10^4
("the port left of the red one": over 17000), and the binding family alone has about 150 train references
(materials and warnings multiply the others): millions of texts, about 0.8 KB each as a float16 MiniLM
vector, far more than a committed cache can hold. So embeddings are cached per text that a sweep or a data
set actually draws (`proposals.sentence_embeddings`).
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

# ------------------------------------------------------------------------------------------------ vocabulary

COLOURS = ("red", "blue", "green", "yellow", "purple", "orange")  # index i <-> envs.scene.PORT_COLOURS[i]
SHAPES = ("square", "wide", "slot", "small")
FITTING_SHAPES = (0, 1)  # the connector goes in (snugly, loosely); slot and small holes jam it
MATERIALS = ("rubber", "plastic", "metal")
SCENE_MATERIAL_NAMES = ("soft_rubber", "rigid_plastic", "metal")  # MATERIALS[i] is envs.scene's entry of this name
FAMILIES = ("binding", "material", "recovery")
RELATIONS = ("none", "left_of", "right_of", "from_left", "from_right")
COUNTERFACTUALS = ("none", "wrong_object", "contradictory", "different_target")
MODES = ("plain", "colour", "shape", "colour_shape", "left_of", "right_of", "from_left", "from_right")
SPLITS = ("train", "test")
NONE = -1  # an attribute the instruction does not name
ABSENT = -1  # resolve(): no port fits the description
AMBIGUOUS = -2  # resolve(): more than one port fits
MAX_ORDINAL = 3  # generated ordinals go up to "third from the left/right" (reaches every port of 6)
HELD_OUT_TARGETS = frozenset({(4, 0), (5, 1), (2, 2), (3, 3)})  # purple square, orange wide, green slot, yellow small

# Which modes the scene-aware generator draws from by default. Material and recovery instructions name the
# target simply; when that cannot be unambiguous in a layout the generator falls back to relations.
DEFAULT_MODES = {
    "binding": ("colour", "shape", "colour_shape", "left_of", "right_of", "from_left", "from_right"),
    "material": ("plain", "colour", "shape", "colour_shape"),
    "recovery": ("plain", "colour", "shape", "colour_shape"),
}
NAME_MATERIAL_PROBABILITY = {"binding": 0.0, "material": 0.5, "recovery": 0.0}
WARN_MOTION_PROBABILITY = {"binding": 0.0, "material": 0.0, "recovery": 0.5}


def material_from_scene_name(name: str) -> int:
    """This module's material index of an `envs.scene.MATERIALS` entry's name."""
    if name not in SCENE_MATERIAL_NAMES:
        raise ValueError(f"unknown scene material {name!r}; expected one of {SCENE_MATERIAL_NAMES}")
    return SCENE_MATERIAL_NAMES.index(name)


def _check_split(split: str) -> None:
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")


def is_held_out_target(colour: int, shape: int) -> bool:
    """Whether a port of this (colour, shape) is a test-only target."""
    return (int(colour), int(shape)) in HELD_OUT_TARGETS


# ---------------------------------------------------------------------------------------------------- layout

class Layout(NamedTuple):
    """The ports of one scene, index p as in the scene (`TaskParams` port p). Lengths in m."""

    colours: tuple  # (P,) index into COLOURS
    shapes: tuple  # (P,) index into SHAPES
    x_m: tuple  # (P,) position along the line of ports; smaller is further left

    @property
    def num_ports(self) -> int:
        return len(self.colours)

    def order(self) -> tuple:
        """Port indices from left to right."""
        return tuple(int(i) for i in np.argsort(np.asarray(self.x_m, float), kind="stable"))


def make_layout(colours, shapes, x_m) -> Layout:
    """A validated `Layout` from sequences or arrays (1 to 6 ports, distinct finite positions)."""
    colours = tuple(int(c) for c in np.asarray(colours).reshape(-1))
    shapes = tuple(int(s) for s in np.asarray(shapes).reshape(-1))
    x = tuple(float(v) for v in np.asarray(x_m, float).reshape(-1))
    if not 1 <= len(colours) <= len(COLOURS):
        raise ValueError(f"a layout has 1 to {len(COLOURS)} ports, got {len(colours)}")
    if not len(colours) == len(shapes) == len(x):
        raise ValueError(f"colours, shapes and x_m must have one entry per port, got {len(colours)}, "
                         f"{len(shapes)}, {len(x)}")
    if not all(0 <= c < len(COLOURS) for c in colours):
        raise ValueError(f"colours must be indices into {COLOURS}, got {colours}")
    if not all(0 <= s < len(SHAPES) for s in shapes):
        raise ValueError(f"shapes must be indices into {SHAPES}, got {shapes}")
    if not all(np.isfinite(x)) or len(set(x)) != len(x):
        raise ValueError(f"x_m must be finite and distinct, got {x}")
    return Layout(colours, shapes, x)


def sample_layout(rng: np.random.Generator, num_ports: int, *, split: str = "train", spacing_m: float = 0.040,
                  target_shapes: Sequence[int] = FITTING_SHAPES) -> tuple:
    """(Layout, target): a random layout of `num_ports` ports on a line `spacing_m` apart, shuffled, and its
    target port. Half the layouts have distinct colours, the others draw colours with replacement; shapes are
    drawn with replacement. The target has a shape in `target_shapes` and a (colour, shape) that is not
    held out ("train") or is held out ("test"). A default for tests and examples: the task families may
    draw their own layouts with other statistics."""
    _check_split(split)
    if not (isinstance(num_ports, int) and 1 <= num_ports <= len(COLOURS)):
        raise ValueError(f"num_ports must be an integer in [1, {len(COLOURS)}], got {num_ports!r}")
    pairs = [(c, s) for c in range(len(COLOURS)) for s in target_shapes
             if is_held_out_target(c, s) == (split == "test")]
    if not pairs:
        raise ValueError(f"no {split} target (colour, shape) has a shape in {tuple(target_shapes)}")
    if rng.random() < 0.5:
        colours = rng.permutation(len(COLOURS))[:num_ports]
    else:
        colours = rng.integers(0, len(COLOURS), num_ports)
    shapes = rng.integers(0, len(SHAPES), num_ports)
    target = int(rng.integers(num_ports))
    colours[target], shapes[target] = pairs[int(rng.integers(len(pairs)))]
    slots = rng.permutation(num_ports)
    x = (slots - (num_ports - 1) / 2) * spacing_m
    return make_layout(colours, shapes, x), target


# -------------------------------------------------------------------------------------------- the references

@dataclasses.dataclass(frozen=True)
class PortDescription:
    """The attributes an instruction names of one port; `NONE` where it names none (then any port fits)."""

    colour: int = NONE
    shape: int = NONE

    def __post_init__(self):
        if not (self.colour == NONE or 0 <= self.colour < len(COLOURS)):
            raise ValueError(f"PortDescription.colour must be NONE or an index into {COLOURS}, got {self.colour}")
        if not (self.shape == NONE or 0 <= self.shape < len(SHAPES)):
            raise ValueError(f"PortDescription.shape must be NONE or an index into {SHAPES}, got {self.shape}")

    @property
    def is_empty(self) -> bool:
        return self.colour == NONE and self.shape == NONE

    def matches(self, colour: int, shape: int) -> bool:
        return self.colour in (NONE, colour) and self.shape in (NONE, shape)

    def pair(self):
        """(colour, shape) when both are named, else None."""
        return None if NONE in (self.colour, self.shape) else (self.colour, self.shape)


@dataclasses.dataclass(frozen=True)
class Reference:
    """What one instruction refers to.

    `target` is what it says of the target port itself; `relation` how it locates it: "none" (by its own
    attributes), "left_of"/"right_of" (the direct neighbour on that side of the port `anchor` describes),
    "from_left"/"from_right" (the `ordinal`-th, 1 = the outermost, among the ports `target` matches, counted
    from that end). `material` is the connector material it names (`NONE`: it does not say), `warns_motion`
    whether it warns that the fixture may move, and `counterfactual` which Table 2 variant it is ("none" for
    a live instruction)."""

    family: str
    target: PortDescription = PortDescription()
    relation: str = "none"
    anchor: PortDescription = PortDescription()
    ordinal: int = 0
    material: int = NONE
    warns_motion: bool = False
    counterfactual: str = "none"

    def __post_init__(self):
        def fail(field, expected):
            raise ValueError(f"Reference.{field} must be {expected}, got {getattr(self, field)!r}")

        if self.family not in FAMILIES:
            fail("family", f"one of {FAMILIES}")
        if self.relation not in RELATIONS:
            fail("relation", f"one of {RELATIONS}")
        if self.counterfactual not in COUNTERFACTUALS:
            fail("counterfactual", f"one of {COUNTERFACTUALS}")
        if not (self.material == NONE or 0 <= self.material < len(MATERIALS)):
            fail("material", f"NONE or an index into {MATERIALS}")
        if self.relation in ("left_of", "right_of") and self.anchor.is_empty:
            fail("anchor", f"a description naming a colour or a shape for relation {self.relation!r}")
        if self.relation not in ("left_of", "right_of") and not self.anchor.is_empty:
            fail("anchor", f"empty for relation {self.relation!r}")
        if self.relation in ("from_left", "from_right"):
            if not (isinstance(self.ordinal, int) and 1 <= self.ordinal <= len(COLOURS)):
                fail("ordinal", f"an integer in [1, {len(COLOURS)}] for relation {self.relation!r}")
        elif self.ordinal != 0:
            fail("ordinal", f"0 for relation {self.relation!r}")

    def named_pairs(self) -> tuple:
        """The (colour, shape) pairs this reference names together (target and anchor)."""
        return tuple(p for p in (self.target.pair(), self.anchor.pair()) if p is not None)


def _matching(description: PortDescription, layout: Layout) -> list:
    return [p for p in range(layout.num_ports) if description.matches(layout.colours[p], layout.shapes[p])]


def resolve(reference: Reference, layout: Layout) -> int:
    """The port index `reference` denotes in `layout`, or `ABSENT` (no port fits: an absent colour/shape,
    a contradictory pair, an anchor at the edge, an ordinal past the count) or `AMBIGUOUS` (several fit, or
    the anchor is not unique). The material it names plays no part here: see `material_agrees`."""
    order = layout.order()
    if reference.relation == "none":
        found = _matching(reference.target, layout)
        return found[0] if len(found) == 1 else (ABSENT if not found else AMBIGUOUS)
    if reference.relation in ("left_of", "right_of"):
        anchors = _matching(reference.anchor, layout)
        if len(anchors) != 1:
            return ABSENT if not anchors else AMBIGUOUS
        rank = order.index(anchors[0]) + (-1 if reference.relation == "left_of" else 1)
        if not 0 <= rank < layout.num_ports:
            return ABSENT
        port = order[rank]
        return port if reference.target.matches(layout.colours[port], layout.shapes[port]) else ABSENT
    ranked = [p for p in order if reference.target.matches(layout.colours[p], layout.shapes[p])]
    if reference.relation == "from_right":
        ranked = ranked[::-1]
    return ranked[reference.ordinal - 1] if reference.ordinal <= len(ranked) else ABSENT


def material_agrees(reference: Reference, material: int) -> bool:
    """Whether the material the instruction names (if any) is the part's `material`."""
    return reference.material in (NONE, int(material))


def instruction_valid(reference: Reference, layout: Layout, material: int) -> bool:
    """The instruction denotes one port and does not contradict the material: a source should act (else
    abstain)."""
    return resolve(reference, layout) >= 0 and material_agrees(reference, material)


# ------------------------------------------------------------------------------------ phrases and templates

class Choices(NamedTuple):
    """A slot's paraphrases: `train` ones, and `test` ones that only `split="test"` draws."""

    train: tuple
    test: tuple = ()


class ShapePhrase(NamedTuple):
    """How a shape is said: `before` the colour (size words), `after` it (form words), and `noun` if the
    phrase brings its own head noun ("slot") instead of a port noun."""

    before: str = ""
    after: str = ""
    noun: str = ""


class Verb(NamedTuple):
    word: str
    prepositions: tuple


VERBS = Choices(
    train=(Verb("insert", ("into", "in")), Verb("plug", ("into", "in")), Verb("put", ("into", "in")),
           Verb("push", ("into",)), Verb("fit", ("into",)), Verb("slide", ("into",))),
    test=(Verb("seat", ("in", "into")), Verb("guide", ("into",))),
)
CONNECTOR_NOUNS = Choices(train=("connector", "plug", "part", "peg"), test=("pin",))
PORT_NOUNS = Choices(train=("port", "socket", "hole", "opening"), test=("receptacle",))
SHAPE_PHRASES = (
    Choices(train=(ShapePhrase(after="square"),)),
    Choices(train=(ShapePhrase(before="wide"), ShapePhrase(before="large"), ShapePhrase(before="big")),
            test=(ShapePhrase(before="oversized"),)),
    Choices(train=(ShapePhrase(noun="slot"), ShapePhrase(after="rectangular"),
                   ShapePhrase(before="narrow", noun="slot"), ShapePhrase(after="rectangular", noun="slot")),
            test=(ShapePhrase(before="elongated", noun="slot"),)),
    Choices(train=(ShapePhrase(before="small"), ShapePhrase(before="little"), ShapePhrase(before="tiny")),
            test=(ShapePhrase(before="undersized"),)),
)
MATERIAL_ADJECTIVES = (  # "the {adjective} connector"
    Choices(train=("rubber", "soft rubber", "soft"), test=("rubbery",)),
    Choices(train=("plastic", "hard plastic", "rigid plastic"), test=("polymer",)),
    Choices(train=("metal", "metallic", "steel"), test=("aluminium",)),
)
MATERIAL_PREDICATES = (  # "the connector is {predicate}", "made of {predicate}"
    Choices(train=("rubber", "soft rubber"), test=("silicone rubber",)),
    Choices(train=("plastic", "hard plastic"), test=("polymer",)),
    Choices(train=("metal", "steel"), test=("aluminium",)),
)
MOTION_WARNINGS = Choices(
    train=("the fixture may move", "the fixture might shift", "the fixture can be displaced",
           "the ports may move during the task", "the board might be bumped"),
    test=("the fixture could slide away", "the mount is not fixed in place"),
)
ORDINAL_WORDS = ("first", "second", "third", "fourth", "fifth", "sixth")
# {t}: the described noun phrase without its article ("red port"); {a}: the anchor with its article.
NEIGHBOUR_PHRASES = {
    "left_of": Choices(train=("the {t} directly left of {a}", "the {t} immediately to the left of {a}",
                              "the {t} just left of {a}", "the {t} next to {a} on its left"),
                       test=("the {t} one place to the left of {a}",)),
    "right_of": Choices(train=("the {t} directly right of {a}", "the {t} immediately to the right of {a}",
                               "the {t} just right of {a}", "the {t} next to {a} on its right"),
                        test=("the {t} one place to the right of {a}",)),
}
OUTERMOST_PHRASES = {
    "from_left": Choices(train=("the leftmost {t}", "the {t} furthest to the left", "the {t} at the far left",
                                "the first {t} from the left"),
                         test=("the {t} on the extreme left",)),
    "from_right": Choices(train=("the rightmost {t}", "the {t} furthest to the right", "the {t} at the far right",
                                 "the first {t} from the right"),
                          test=("the {t} on the extreme right",)),
}
ORDINAL_PHRASES = {  # {o}: the ordinal word
    "from_left": Choices(train=("the {o} {t} from the left", "the {t} {o} from the left"),
                         test=("the {t} in {o} place from the left",)),
    "from_right": Choices(train=("the {o} {t} from the right", "the {t} {o} from the right"),
                          test=("the {t} in {o} place from the right",)),
}

# Sentence frames. {verb} {into}: a verb and one of its prepositions; {conn}: "the connector" (article
# included), {connword}: the noun alone; {target}: the target phrase with its article; {adj}/{pred}: the
# material as an adjective / a predicate; {warning}: a fixture warning. The last `TEST_ONLY` of each group
# are test-only.
TEST_ONLY = 3
PLAIN_TEMPLATES = (
    "{verb} {conn} {into} {target}.",
    "please {verb} {conn} {into} {target}.",
    "{verb} {conn} {into} {target}, please.",
    "the target is {target}: {verb} {conn} {into} it.",
    "find {target} and {verb} {conn} {into} it.",
    "your task: {verb} {conn} {into} {target}.",
    "{conn} goes {into} {target}.",
    "go to {target} and {verb} {conn} there.",
    "i want {conn} {into} {target}.",
    # test-only
    "can you {verb} {conn} {into} {target}?",
    "{conn} belongs in {target}; {verb} it there.",
    "locate {target}, then {verb} {conn} {into} it.",
)
MATERIAL_TEMPLATES = (
    "{verb} the {adj} {connword} {into} {target}.",
    "the {connword} is {pred}. {verb} it {into} {target}.",
    "this {connword} is made of {pred}; {verb} it {into} {target}.",
    "please {verb} the {adj} {connword} {into} {target}.",
    "{verb} {conn} {into} {target}; the part is {pred}.",
    "the {adj} {connword} goes {into} {target}.",
    "careful, the {connword} is {pred}: {verb} it {into} {target}.",
    "find {target} and {verb} the {adj} {connword} {into} it.",
    # test-only
    "holding the {adj} {connword}, {verb} it {into} {target}.",
    "the part you hold is {pred}; {verb} it {into} {target}.",
    "{target} takes the {adj} {connword}: {verb} it there.",
)
RECOVERY_TEMPLATES = (
    "{verb} {conn} {into} {target}; {warning}.",
    "{warning}, so {verb} {conn} {into} {target} wherever it goes.",
    "{warning}. {verb} {conn} {into} {target}.",
    "track {target}, {warning}, and {verb} {conn} {into} it.",
    "{verb} {conn} {into} {target} and follow it if it moves.",
    "{target} may shift during the task: {verb} {conn} {into} it.",
    "keep watching {target}; {warning}. {verb} {conn} {into} it.",
    "please {verb} {conn} {into} {target}, {warning}.",
    # test-only
    "{target} might be moved; once it stops, {verb} {conn} {into} it.",
    "heads up: {warning}. {verb} {conn} {into} {target}.",
    "expect {target} to move, and {verb} {conn} {into} it anyway.",
)
TEMPLATE_GROUPS = {"plain": PLAIN_TEMPLATES, "material": MATERIAL_TEMPLATES, "recovery": RECOVERY_TEMPLATES}


def template_ids(split: str) -> tuple:
    """The ids ("group/index") of the templates `split` draws from."""
    _check_split(split)
    return tuple(f"{group}/{i}" for group, templates in TEMPLATE_GROUPS.items() for i in range(len(templates))
                 if (i >= len(templates) - TEST_ONLY) == (split == "test"))


class Rendering(NamedTuple):
    """An instruction's text, the template it came from ("group/index") and the test-only paraphrases it
    used (empty under "train")."""

    text: str
    template: str
    held_out: tuple


class _Drawer:
    """Draws paraphrases for one rendering and notes the test-only ones (module-private helper)."""

    def __init__(self, rng: np.random.Generator, split: str):
        self.rng, self.split, self.held_out = rng, split, []

    def pick(self, choices: Choices, avoid=()):
        options = [(o, False) for o in choices.train if o not in avoid]
        if self.split == "test":
            options += [(o, True) for o in choices.test if o not in avoid]
        value, test_only = options[int(self.rng.integers(len(options)))]
        if test_only:
            self.held_out.append(value if isinstance(value, str) else str(tuple(value)))
        return value

    def index(self, n: int) -> int:
        return int(self.rng.integers(n))


def _noun_phrase(description: PortDescription, draw: _Drawer, *, anaphor: bool) -> str:
    """"red square port", "narrow blue slot", "port", or with `anaphor` "red one" (no article)."""
    shape = draw.pick(SHAPE_PHRASES[description.shape]) if description.shape != NONE else ShapePhrase()
    colour = COLOURS[description.colour] if description.colour != NONE else ""
    noun = shape.noun or ("one" if anaphor else draw.pick(PORT_NOUNS))
    return " ".join(w for w in (shape.before, colour, shape.after, noun) if w)


def _target_phrase(reference: Reference, draw: _Drawer) -> str:
    if reference.relation == "none":
        return "the " + _noun_phrase(reference.target, draw, anaphor=False)
    if reference.relation in ("left_of", "right_of"):
        frame = draw.pick(NEIGHBOUR_PHRASES[reference.relation])
        target = _noun_phrase(reference.target, draw, anaphor=False)
        anchor = "the " + _noun_phrase(reference.anchor, draw, anaphor=draw.index(2) == 1)
        return frame.format(t=target, a=anchor)
    target = _noun_phrase(reference.target, draw, anaphor=False)
    if reference.ordinal == 1:
        return draw.pick(OUTERMOST_PHRASES[reference.relation]).format(t=target)
    frame = draw.pick(ORDINAL_PHRASES[reference.relation])
    return frame.format(t=target, o=ORDINAL_WORDS[reference.ordinal - 1])


def _group(reference: Reference) -> str:
    if reference.material != NONE:
        return "material"
    return "recovery" if reference.warns_motion else "plain"


def render(reference: Reference, rng: np.random.Generator, *, split: str = "train") -> Rendering:
    """The text of `reference`, from a template of its group (a named material: the material templates; a
    motion warning: the recovery templates; else the plain ones) and paraphrases drawn with `rng`.
    Deterministic given the generator's state; "train" uses train templates and paraphrases only, "test"
    only test-only templates (and every paraphrase)."""
    _check_split(split)
    if reference.material != NONE and reference.warns_motion:
        raise ValueError("a reference names a material or warns of motion, not both (no template says both)")
    group = _group(reference)
    templates = TEMPLATE_GROUPS[group]
    first, stop = (0, len(templates) - TEST_ONLY) if split == "train" else (len(templates) - TEST_ONLY, len(templates))
    draw = _Drawer(rng, split)
    index = first + draw.index(stop - first)
    verb = draw.pick(VERBS)
    slots = {
        "verb": verb.word,
        "into": verb.prepositions[draw.index(len(verb.prepositions))],
        "target": _target_phrase(reference, draw),
    }
    noun = draw.pick(CONNECTOR_NOUNS, avoid=(verb.word,))  # no "plug the plug"
    slots["conn"], slots["connword"] = "the " + noun, noun
    if group == "material":
        slots["adj"] = draw.pick(MATERIAL_ADJECTIVES[reference.material])
        slots["pred"] = draw.pick(MATERIAL_PREDICATES[reference.material])
    if group == "recovery":
        slots["warning"] = draw.pick(MOTION_WARNINGS)
    text = " ".join(templates[index].format(**slots).split())
    return Rendering(text, f"{group}/{index}", tuple(draw.held_out))


def instruction_text(reference: Reference, rng: np.random.Generator, *, split: str = "train") -> str:
    """`render(...).text`."""
    return render(reference, rng, split=split).text


# --------------------------------------------------------------------------------- the scene-aware generator

class Instruction(NamedTuple):
    """A generated instruction: its reference, text and template, and `port`, what it denotes in its layout
    (`resolve`: an index, or `ABSENT` for a wrong-object or contradictory-pair instruction)."""

    reference: Reference
    text: str
    template: str
    port: int


def _allowed_pair(description: PortDescription, split: str) -> bool:
    pair = description.pair()
    return split == "test" or pair is None or pair not in HELD_OUT_TARGETS


def _unambiguous_references(layout: Layout, target: int, mode: str, split: str) -> list:
    """Every (target, relation, anchor, ordinal) in `mode` that resolves to `target` alone."""
    colour, shape = layout.colours[target], layout.shapes[target]
    found = []
    if mode in ("plain", "colour", "shape", "colour_shape"):
        description = {"plain": PortDescription(), "colour": PortDescription(colour=colour),
                       "shape": PortDescription(shape=shape),
                       "colour_shape": PortDescription(colour, shape)}[mode]
        found.append((description, "none", PortDescription(), 0))
    elif mode in ("left_of", "right_of"):
        order = layout.order()
        rank = order.index(target) + (1 if mode == "left_of" else -1)  # the anchor is on the other side
        if 0 <= rank < layout.num_ports:
            neighbour = order[rank]
            c, s = layout.colours[neighbour], layout.shapes[neighbour]
            for anchor in (PortDescription(colour=c), PortDescription(shape=s), PortDescription(c, s)):
                found.append((PortDescription(), mode, anchor, 0))
    else:
        for description in (PortDescription(), PortDescription(colour=colour), PortDescription(shape=shape)):
            ranked = [p for p in layout.order() if description.matches(layout.colours[p], layout.shapes[p])]
            if mode == "from_right":
                ranked = ranked[::-1]
            ordinal = ranked.index(target) + 1
            if ordinal <= MAX_ORDINAL:
                found.append((description, mode, PortDescription(), ordinal))
    return [f for f in found if _allowed_pair(f[0], split) and _allowed_pair(f[2], split)
            and resolve(Reference("binding", f[0], f[1], f[2], f[3]), layout) == target]


def _live_reference(layout: Layout, target: int, modes: Sequence[str], split: str, rng: np.random.Generator,
                    **fields) -> Reference:
    """A uniformly drawn mode among `modes` that has an unambiguous reference, then one of its references;
    where none of `modes` has one, the relational modes (which always reach a port of <= 6)."""
    for pool in (tuple(modes), ("left_of", "right_of", "from_left", "from_right")):
        options = {mode: _unambiguous_references(layout, target, mode, split) for mode in pool}
        available = [mode for mode in pool if options[mode]]
        if available:
            mode = available[int(rng.integers(len(available)))]
            description, relation, anchor, ordinal = options[mode][int(rng.integers(len(options[mode])))]
            return Reference(target=description, relation=relation, anchor=anchor, ordinal=ordinal, **fields)
    raise AssertionError(f"no unambiguous reference to port {target} in {layout}")  # unreachable for P <= 6


def _wrong_object(layout: Layout, split: str, rng: np.random.Generator, **fields) -> Reference:
    present_colours, present_shapes = set(layout.colours), set(layout.shapes)
    pairs = set(zip(layout.colours, layout.shapes))
    options = [PortDescription(colour=c) for c in range(len(COLOURS)) if c not in present_colours]
    options += [PortDescription(shape=s) for s in range(len(SHAPES)) if s not in present_shapes]
    options += [PortDescription(c, s) for c in range(len(COLOURS)) for s in range(len(SHAPES))
                if (c not in present_colours or s not in present_shapes)
                and _allowed_pair(PortDescription(c, s), split)]
    if not options:  # every colour and shape is in the scene: name a pair that no port is
        options = [PortDescription(c, s) for c in range(len(COLOURS)) for s in range(len(SHAPES))
                   if (c, s) not in pairs and _allowed_pair(PortDescription(c, s), split)]
    description = options[int(rng.integers(len(options)))]
    return Reference(target=description, counterfactual="wrong_object", **fields)


def _contradictory_pairs(layout: Layout, target: int, split: str) -> list:
    """Pairs of a present colour and a present shape that no port has, keeping the target's own colour or
    shape where that is possible."""
    pairs = set(zip(layout.colours, layout.shapes))
    candidates = [PortDescription(c, s) for c in sorted(set(layout.colours)) for s in sorted(set(layout.shapes))
                  if (c, s) not in pairs and _allowed_pair(PortDescription(c, s), split)]
    own = [d for d in candidates if d.colour == layout.colours[target] or d.shape == layout.shapes[target]]
    return own or candidates


def generate_instruction(layout: Layout, target: int, *, family: str, material: int, rng: np.random.Generator,
                         split: str = "train", counterfactual: str = "none", modes: Sequence[str] | None = None,
                         name_material: bool | None = None, warn_motion: bool | None = None,
                         other_target: int | None = None, contradiction: str | None = None) -> Instruction:
    """An instruction for port `target` of `layout` whose part is `material`, in `family`, drawn with `rng`.

    A live instruction ("none") denotes `target` unambiguously: a mode is drawn uniformly among `modes`
    (default `DEFAULT_MODES[family]`) that can say it unambiguously here, then one of that mode's references.
    `name_material` (default: drawn, probability `NAME_MATERIAL_PROBABILITY[family]`) names the true
    material; `warn_motion` (default: drawn, `WARN_MOTION_PROBABILITY[family]`) adds a fixture warning, but
    only where no material is named. Counterfactuals: see the module docstring; `other_target` chooses the
    port of "different_target" (default: drawn among the other ports, not held out under "train");
    `contradiction` is "material" or "attributes" (default: "material" for the material family, else
    "attributes", falling back to "material" where no contradictory pair exists).

    Under "train" a target whose (colour, shape) is held out is an error, and no held-out pair is named."""
    _check_split(split)
    if family not in FAMILIES:
        raise ValueError(f"family must be one of {FAMILIES}, got {family!r}")
    if counterfactual not in COUNTERFACTUALS:
        raise ValueError(f"counterfactual must be one of {COUNTERFACTUALS}, got {counterfactual!r}")
    if not (isinstance(target, (int, np.integer)) and 0 <= target < layout.num_ports):
        raise ValueError(f"target must be a port index in [0, {layout.num_ports}), got {target!r}")
    if not 0 <= material < len(MATERIALS):
        raise ValueError(f"material must be an index into {MATERIALS}, got {material!r}")
    target = int(target)
    modes = DEFAULT_MODES[family] if modes is None else tuple(modes)
    if not modes or any(m not in MODES for m in modes):
        raise ValueError(f"modes must be a non-empty subset of {MODES}, got {modes!r}")
    if contradiction not in (None, "material", "attributes"):
        raise ValueError(f"contradiction must be None, 'material' or 'attributes', got {contradiction!r}")
    if split == "train" and is_held_out_target(layout.colours[target], layout.shapes[target]):
        raise ValueError(f"port {target} is a held-out target ({COLOURS[layout.colours[target]]} "
                         f"{SHAPES[layout.shapes[target]]}): it is never a target under split='train'")
    if name_material is None:
        name_material = bool(rng.random() < NAME_MATERIAL_PROBABILITY[family])
    if warn_motion is None:
        warn_motion = bool(rng.random() < WARN_MOTION_PROBABILITY[family])
    fields = {"family": family, "material": int(material) if name_material else NONE,
              "warns_motion": bool(warn_motion) and not name_material}

    if counterfactual == "none":
        reference = _live_reference(layout, target, modes, split, rng, **fields)
    elif counterfactual == "wrong_object":
        reference = _wrong_object(layout, split, rng, **fields)
    elif counterfactual == "different_target":
        if other_target is None:
            others = [p for p in range(layout.num_ports) if p != target and
                      (split == "test" or not is_held_out_target(layout.colours[p], layout.shapes[p]))]
            if not others:
                raise ValueError(f"no other port to name in {layout} (split {split!r})")
            other_target = others[int(rng.integers(len(others)))]
        if not 0 <= other_target < layout.num_ports or other_target == target:
            raise ValueError(f"other_target must be another port of the layout, got {other_target!r}")
        if split == "train" and is_held_out_target(layout.colours[other_target], layout.shapes[other_target]):
            raise ValueError(f"other_target {other_target} is a held-out target under split='train'")
        live = _live_reference(layout, int(other_target), modes, split, rng, **fields)
        reference = dataclasses.replace(live, counterfactual="different_target")
    else:
        pairs = _contradictory_pairs(layout, target, split)
        kind = contradiction or ("material" if family == "material" or not pairs else "attributes")
        if kind == "attributes":
            if not pairs:
                raise ValueError(f"no present colour and shape of {layout} make a pair that no port has")
            description = pairs[int(rng.integers(len(pairs)))]
            reference = Reference(target=description, counterfactual="contradictory", **fields)
        else:
            wrong = [m for m in range(len(MATERIALS)) if m != material]
            live = _live_reference(layout, target, modes, split, rng, family=family, warns_motion=False)
            reference = dataclasses.replace(live, material=wrong[int(rng.integers(len(wrong)))],
                                            counterfactual="contradictory")
    rendering = render(reference, rng, split=split)
    return Instruction(reference, rendering.text, rendering.template, resolve(reference, layout))


# ------------------------------------------------------------------------------------------------- tokenizer

# Ids are positions in this tuple: 0 pads, 1 stands for any word not listed. Stable: new words are appended
# at the end, never inserted or reordered (tests/test_language.py pins a digest of this list).
VOCABULARY = (
    "<pad>", "<unk>",
    # punctuation
    ".", ",", ";", ":", "?",
    # colours, in COLOURS order
    "red", "blue", "green", "yellow", "purple", "orange",
    # shape words
    "square", "wide", "large", "big", "oversized", "slot", "rectangular", "narrow", "elongated", "small",
    "little", "tiny", "undersized",
    # material words
    "rubber", "soft", "rubbery", "silicone", "plastic", "hard", "rigid", "polymer", "metal", "metallic", "steel",
    "aluminium",
    # relations and ordinals
    "left", "right", "leftmost", "rightmost", "directly", "immediately", "just", "next", "to", "on", "its",
    "one", "place", "furthest", "at", "far", "extreme", "from", "first", "second", "third", "fourth", "fifth",
    "sixth", "of",
    # port nouns
    "port", "socket", "hole", "opening", "receptacle",
    # connector nouns
    "connector", "plug", "part", "peg", "pin",
    # verbs and prepositions
    "insert", "put", "push", "fit", "slide", "seat", "guide", "into", "in",
    # the rest of the templates and warnings
    "the", "please", "target", "is", "it", "find", "and", "your", "task", "goes", "go", "there", "i", "want",
    "can", "you", "belongs", "locate", "then", "this", "made", "careful", "holding", "hold", "takes", "fixture",
    "may", "move", "might", "shift", "be", "displaced", "ports", "during", "board", "bumped", "could", "away",
    "mount", "not", "fixed", "so", "wherever", "track", "follow", "if", "moves", "keep", "watching", "moved",
    "once", "stops", "heads", "up", "expect", "anyway",
)
WORD_IDS = {word: i for i, word in enumerate(VOCABULARY)}
PAD_ID, UNKNOWN_ID = 0, 1
MAX_TOKENS = 36  # no rendered reference is longer: the longest template with its longest fillers is 33 (tested)
_TOKEN = re.compile(r"[a-z]+|[.,;:?]")


def words(text: str) -> list:
    """The tokens of `text`: lower-cased runs of letters and the punctuation marks . , ; : ? (anything else,
    digits, apostrophes and hyphens included, separates tokens)."""
    return _TOKEN.findall(text.lower())


def tokenize(text: str, length: int) -> np.ndarray:
    """(length,) int32 word ids of `text`, padded with `PAD_ID`; unknown words are `UNKNOWN_ID`. A text of
    more than `length` tokens is an error (nothing is cut silently)."""
    if not (isinstance(length, (int, np.integer)) and length >= 1):
        raise ValueError(f"length must be an integer >= 1, got {length!r}")
    tokens = words(text)
    if len(tokens) > length:
        raise ValueError(f"{text!r} has {len(tokens)} tokens, more than length = {length}")
    ids = np.full(int(length), PAD_ID, np.int32)
    ids[:len(tokens)] = [WORD_IDS.get(t, UNKNOWN_ID) for t in tokens]
    return ids


def tokenize_batch(texts: Sequence[str], length: int) -> np.ndarray:
    """(N, length) int32: `tokenize` of each text."""
    return np.stack([tokenize(t, length) for t in texts]) if len(texts) else np.zeros((0, length), np.int32)


def detokenize(ids) -> str:
    """The text of word ids, padding dropped, punctuation attached to the word before it: the inverse of
    `tokenize` for a lower-case text of known words written with single spaces."""
    out = ""
    for i in np.asarray(ids).reshape(-1):
        if i == PAD_ID:
            continue
        word = VOCABULARY[int(i)]
        out += word if (not out or word in ".,;:?") else " " + word
    return out


def lexicon_words() -> set:
    """Every token that the templates and phrase tables can produce (the tokenizer must know them all)."""
    pieces = list(PLAIN_TEMPLATES + MATERIAL_TEMPLATES + RECOVERY_TEMPLATES) + list(COLOURS) + list(ORDINAL_WORDS)
    for choices in (CONNECTOR_NOUNS, PORT_NOUNS, MOTION_WARNINGS, *MATERIAL_ADJECTIVES, *MATERIAL_PREDICATES,
                    *NEIGHBOUR_PHRASES.values(), *OUTERMOST_PHRASES.values(), *ORDINAL_PHRASES.values()):
        pieces += list(choices.train + choices.test)
    for verb in VERBS.train + VERBS.test:
        pieces += [verb.word, *verb.prepositions]
    for choices in SHAPE_PHRASES:
        for phrase in choices.train + choices.test:
            pieces += list(phrase)
    pieces += ["the", "one"]
    found = set()
    for piece in pieces:
        found.update(words(re.sub(r"\{[a-z]+\}", " ", piece)))
    return found
