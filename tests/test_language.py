import pytest
from goalvlm.language import broader_name, head_noun, is_description, named_landmarks


@pytest.mark.parametrize("goal, head", [
    ("the small light blue cushion on the armchair in the living room", "cushion"),
    ("the large silver cooking pot on the kitchen counter in the kitchen", "cooking pot"),
    ("the small natural wood coffee table next to the sofa in the living room", "coffee table"),
    ("the white shoes against the wall in the bedroom", "shoes"),
    ("the small dark brown kitchen counter next to the window in the kitchen", "kitchen counter"),
    ("a red mug in front of the microwave", "mug"),
    ("Light switch", "light switch"),  # "light" is a tone only in front of a colour
    ("tv stand", "tv stand"),
    ("the black", "black"),  # a modifier alone is kept: never an empty prompt
])
def test_head_noun_is_the_object_the_goal_names(goal, head):
    assert head_noun(goal) == head


def test_bare_categories_are_not_descriptions():
    assert not is_description("Coffee  table")
    assert is_description("the green lawn mower next to the refrigerator in the garage")
    assert is_description("small mug")


@pytest.mark.parametrize("name, broader", [
    ("glass door", "door"), ("Bathroom  Sink", "sink"), ("the coffee table", "table"), ("sofa", None), ("", None),
])
def test_broader_name_is_the_last_word_of_a_compound(name, broader):
    assert broader_name(name) == broader


@pytest.mark.parametrize("text, named", [
    ("the white air conditioner above the desk in the bedroom", ["desk"]),
    ("the brown tv stand next to the sofa and the bookshelf in the living room", ["bookshelf", "sofa"]),
    ("the black tv on the tv stand in the living room", ["tv stand"]),  # not "tv" again
    ("the navy bathroom sink next to the window in the bathroom", []),  # no window among the labels
    ("tv stand", []),
])
def test_named_landmarks_are_the_labels_of_a_descriptions_relations(text, named):
    labels = ["desk", "sofa", "bookshelf", "tv", "tv stand", "bathroom sink", "Air Conditioner"]
    assert named_landmarks(text, labels) == named
