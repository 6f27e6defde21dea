"""What colour a detected object is, and how well that fits the colour a description names.

A description ("the yellow book on the bookshelf in the bedroom") names one instance, but a text-prompted
detector asked for the landmark "book" scores every book alike, so the object memory holds several books
and cannot say which one is meant. The RGB image helps: each remembered instance keeps the colour its
masks showed (``mask_colour``), and the detection score of each instance of the description's head noun is
lowered by how far that colour is from the named one (``colour_distance``; ``ObjectMemory.head_noun_ranked``
with ``policy.memory_colour_weight``). A penalty, not a key before the score: the score is the stronger cue
(most wrong candidates are weak detections), the colour the tie-breaker between good ones.

* **Named colours** come from matplotlib's colour tables (the xkcd colour survey's 949 names, then CSS4):
  general knowledge of what "navy" or "beige" looks like, not the simulator's palette. A colour word the
  tables do not know ("natural wood") names no colour.
* **Observed colour**: the median RGB of the best-lit quarter of a mask's pixels. Shading and texture scale
  a surface's colour down; the brightest pixels (faces turned to the light) are nearest the surface's own
  colour, and the median ignores the few pixels of a neighbour a mask bled onto.
* **Distance** in CIE L*a*b* with lightness down-weighted (``LIGHTNESS_WEIGHT``): shading moves lightness
  most, hue and chroma little. It ranks instances of one kind against each other; it is not a classifier,
  so a palette a little off the survey's colours ranks the same way. Its limit: colours that differ in
  lightness only (white / light grey / silver, red / dark red) are told apart only where the object is
  well lit, as shade darkens a white object towards grey (a mid grey is the weakest case).
"""

from __future__ import annotations

import functools
import re

import cv2
import numpy as np

from goalvlm.language import named_colour_phrase

LIGHTNESS_WEIGHT = 0.5  # half the weight of a*/b*: a surface in shade is darker, not another hue
MIN_MASK_PIXELS = 12  # fewer pixels than this say little about a colour (a far, mostly occluded object)


@functools.cache
def _colour_table() -> dict[str, tuple[float, float, float]]:
    from matplotlib import colors

    table: dict[str, tuple[float, float, float]] = {}
    for name, value in colors.CSS4_COLORS.items():
        table[name] = colors.to_rgb(value)
    # the survey's names are phrases ("light blue", "dark grey") as descriptions write them; they win over
    # CSS4's run-together ones ("lightblue")
    for name, value in colors.XKCD_COLORS.items():
        table[name.removeprefix("xkcd:")] = colors.to_rgb(value)
    return table


def _normalise(name: str) -> str:
    words = re.findall(r"[a-z]+", name.lower())
    return " ".join("grey" if w == "gray" else w for w in words)


def named_rgb(name: str) -> np.ndarray | None:
    """RGB in [0, 255] of a colour name ("light grey", "navy"), or None where the tables do not know it."""
    key = _normalise(name)
    table = _colour_table()
    rgb = table.get(key)
    if rgb is None:
        rgb = table.get(key.replace(" ", ""))  # CSS4 writes "lightgrey" (every "gray" name has a "grey" twin)
    return None if rgb is None else np.asarray(rgb, dtype=np.float64) * 255.0


def goal_colour(goal_text: str) -> np.ndarray | None:
    """The RGB of the colour a goal names for its object ("the small light blue cushion ..." -> light blue),
    or None when it names none the tables know."""
    phrase = named_colour_phrase(goal_text)
    return None if phrase is None else named_rgb(phrase)


def mask_colour(rgb: np.ndarray, mask: np.ndarray) -> np.ndarray | None:
    """The colour an object shows in one frame: median RGB of the best-lit quarter of its mask's pixels;
    None for a mask of fewer than ``MIN_MASK_PIXELS`` pixels."""
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"rgb must be (H, W, 3), got {rgb.shape}")
    if mask.shape != rgb.shape[:2]:
        raise ValueError(f"mask shape {mask.shape} does not match the image {rgb.shape[:2]}")
    pixels = rgb[mask.astype(bool)].astype(np.float64)
    if len(pixels) < MIN_MASK_PIXELS:
        return None
    brightness = pixels.sum(axis=1)
    lit = pixels[brightness >= np.percentile(brightness, 75)]
    return np.median(lit, axis=0)


def _lab(rgb: np.ndarray) -> np.ndarray:
    pixel = (np.clip(np.asarray(rgb, dtype=np.float32), 0, 255) / 255.0).reshape(1, 1, 3)
    return cv2.cvtColor(pixel, cv2.COLOR_RGB2Lab).reshape(3).astype(np.float64)


def colour_distance(observed_rgb: np.ndarray, named: np.ndarray) -> float:
    """Distance between an observed and a named colour (RGB in [0, 255]): L*a*b* with lightness weighted by
    ``LIGHTNESS_WEIGHT``. 0 is the same colour; unrelated colours are ~50-150 apart."""
    a, b = _lab(observed_rgb), _lab(named)
    d = a - b
    return float(np.sqrt((LIGHTNESS_WEIGHT * d[0]) ** 2 + d[1] ** 2 + d[2] ** 2))
