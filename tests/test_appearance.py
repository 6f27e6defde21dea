import numpy as np
import pytest
from goalvlm.appearance import MIN_MASK_PIXELS, colour_distance, goal_colour, mask_colour, named_rgb
from goalvlm.language import named_colour_phrase


def test_the_colour_a_description_gives_its_object():
    assert named_colour_phrase("the small light blue cushion on the armchair in the living room") == "light blue"
    # the colour of what it is on is not the object's
    assert named_colour_phrase("the red cushion on the grey sofa") == "red"
    assert named_colour_phrase("the large dark brown wooden wardrobe in the bedroom") == "dark brown"
    assert named_colour_phrase("the wooden bookshelf next to the white desk") is None
    assert named_colour_phrase("refrigerator") is None
    assert named_colour_phrase("the blue") is None  # a lone colour word is the noun phrase itself


def test_colour_names_come_from_general_tables_and_unknown_ones_name_nothing():
    assert np.array_equal(named_rgb("light gray"), named_rgb("light grey"))
    navy = named_rgb("navy")
    assert navy is not None and navy[2] > navy[0] and navy.max() < 128
    assert named_rgb("natural wood") is None
    assert goal_colour("the natural wood bookshelf in the office") is None
    yellow = goal_colour("the yellow book on the bookshelf")
    assert yellow is not None and yellow[0] > 200 and yellow[1] > 200 and yellow[2] < 60


def test_a_masks_colour_is_its_better_lit_surface_not_its_shade_or_a_neighbour_it_bled_onto():
    rng = np.random.default_rng(0)
    yellow = np.array([230.0, 200.0, 50.0])
    shade = rng.uniform(0.5, 1.0, size=(40, 40, 1))
    rgb = np.clip(yellow * shade, 0, 255).astype(np.uint8)
    rgb[:, :4] = (20, 20, 200)  # a blue neighbour the mask bled onto
    mask = np.ones((40, 40), bool)
    seen = mask_colour(rgb, mask)
    assert np.all(np.abs(seen - yellow * 0.94) < 12)  # the median of the best-lit quarter: shade ~0.94
    assert mask_colour(rgb, np.zeros((40, 40), bool)) is None
    few = np.zeros((40, 40), bool)
    few.flat[: MIN_MASK_PIXELS - 1] = True
    assert mask_colour(rgb, few) is None
    with pytest.raises(ValueError):
        mask_colour(rgb[..., 0], mask)
    with pytest.raises(ValueError):
        mask_colour(rgb, mask[:10])


def test_a_shaded_object_is_nearer_its_own_named_colour_than_another_of_its_kinds():
    # instances of one category in the palette a generator might use (not the tables' survey colours), lit
    # as the faces turned to the light are; colours apart in hue or far apart in lightness
    shown = {"yellow": (230, 200, 50), "red": (190, 35, 35), "white": (238, 238, 235),
             "black": (28, 28, 30), "navy": (25, 35, 90), "blue": (40, 80, 190), "beige": (215, 200, 170),
             "dark green": (30, 85, 45), "pink": (230, 140, 170), "purple": (110, 55, 150), "teal": (30, 130, 130)}
    for shade in (0.8, 0.95):
        for name in shown:
            named = named_rgb(name)
            gaps = {other: colour_distance(np.array(rgb) * shade, named) for other, rgb in shown.items()}
            assert min(gaps, key=gaps.get) == name, (shade, name, gaps)
    assert colour_distance(np.array([10.0, 20.0, 30.0]), np.array([10.0, 20.0, 30.0])) == pytest.approx(0.0)
