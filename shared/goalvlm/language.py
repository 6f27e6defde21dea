"""The object a goal names: "the small light blue cushion on the armchair in the living room" -> "cushion".

A description goal asks for one instance; a text-prompted detector scores every instance of the category
for it, a little lower when the attributes do not fit. Comparing the score of the whole description with
the score of its head noun on the same mask tells the named instance from the others of its kind (see
``policy``), so the policy needs the head noun. English object descriptions put it last in the first noun
phrase: cut at the first spatial relation, then drop the leading size, colour and material modifiers.
"""

from __future__ import annotations

import re

_ARTICLES = {"the", "a", "an", "some", "my", "our"}

# the relation that ends the noun phrase; longest first so "in front of" wins over "in"
_RELATIONS = sorted([
    "next to", "in front of", "on top of", "close to", "to the left of", "to the right of", "underneath",
    "on", "in", "at", "by", "near", "under", "beside", "behind", "against", "above", "below", "between",
    "with", "inside", "along", "across", "opposite", "facing", "that", "which", "where",
], key=len, reverse=True)
_RELATION_RE = re.compile(r"\b(?:" + "|".join(re.escape(r) for r in _RELATIONS) + r")\b")

_SIZES = {"small", "large", "big", "tiny", "huge", "little", "tall", "short", "long", "wide", "narrow",
          "medium", "round", "square", "rectangular", "old", "new", "modern", "low", "high"}
_COLOURS = {"white", "black", "grey", "gray", "silver", "gold", "golden", "red", "green", "blue", "yellow",
            "orange", "pink", "purple", "violet", "brown", "beige", "cream", "navy", "olive", "teal", "maroon",
            "ivory", "tan", "turquoise", "charcoal", "burgundy", "khaki", "lavender", "mint", "peach",
            "copper", "bronze", "clear", "transparent", "colourful", "colorful", "striped", "patterned",
            "multicoloured", "multicolored"}
_TONES = {"light", "dark", "pale", "bright", "deep"}  # modifiers only in front of a colour ("light blue")
_MATERIALS = {"wooden", "wood", "natural", "metal", "metallic", "steel", "stainless", "plastic", "leather",
              "fabric", "velvet", "wicker", "ceramic", "porcelain", "marble", "stone", "wool", "woollen",
              "cotton", "paper", "cardboard", "rattan", "chrome", "brass", "oak", "pine", "walnut"}
_MODIFIERS = _SIZES | _COLOURS | _MATERIALS


def _words(text: str) -> list[str]:
    return re.findall(r"[a-z0-9]+(?:[-'][a-z0-9]+)*", text.lower())


def _first_phrase(goal_text: str) -> list[str]:
    """The words of the goal's first noun phrase (cut at the first relation), without leading articles."""
    words = _RELATION_RE.split(" ".join(_words(goal_text)), maxsplit=1)[0].split()
    while words and words[0] in _ARTICLES:
        words = words[1:]
    return words


def head_noun(goal_text: str) -> str:
    """The object a goal names: the goal's first noun phrase without articles and leading modifiers.
    A bare category ("coffee table") comes back unchanged (normalised)."""
    words = _first_phrase(goal_text)
    while len(words) > 1:
        first, second = words[0], words[1]
        if first in _MODIFIERS or (first in _TONES and second in _COLOURS):
            words = words[1:]
        else:
            break
    if not words:  # nothing but a relation ("on the table"): the whole text is all there is
        return " ".join(_words(goal_text))
    return " ".join(words)


def broader_name(object_name: str) -> str | None:
    """The broader name of a compound object name: its last word, the kind of thing it is ("glass door" ->
    "door", "bathroom sink" -> "sink"); None for a one-word name. English compounds put the kind last."""
    words = _words(object_name)
    return words[-1] if len(words) > 1 else None


def named_landmarks(goal_text: str, labels: list[str]) -> list[str]:
    """The ``labels`` a description names after its object, in its relations ("the white air conditioner
    above the desk in the bedroom" -> ["desk"]); a label inside a longer one named there counts as that one
    ("next to the tv stand": "tv stand", not "tv"). Empty for a bare category or a text without relations."""
    text = " ".join(_words(goal_text))
    found = _RELATION_RE.search(text)
    if found is None:
        return []
    rest = f" {text[found.start():]} "
    named = {" ".join(_words(label)) for label in labels}
    named = {label for label in named if label and f" {label} " in rest}
    return sorted(label for label in named
                  if not any(label != other and f" {label} " in f" {other} " for other in named))


def named_colour_phrase(goal_text: str) -> str | None:
    """The colour a goal gives its object: the colour words (with a tone, "light blue") among the modifiers
    in front of the head noun; None when there are none. "the red cushion on the grey sofa" -> "red"."""
    words = _first_phrase(goal_text)
    colour: list[str] = []
    for i, w in enumerate(words[:-1]):  # the last word is the head noun's
        if w in _COLOURS or (w in _TONES and words[i + 1] in _COLOURS):
            colour.append(w)
        elif colour or w not in _MODIFIERS:
            break
    return " ".join(colour) or None


def is_description(goal_text: str) -> bool:
    """Does the goal say more than its object (attributes, relations, a room)?"""
    return head_noun(goal_text) != " ".join(_words(goal_text))
