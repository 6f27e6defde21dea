import json

import pytest
from goalvlm.memory import ObjectMemory
from goalvlm.text import get_text_encoder


@pytest.fixture(scope="module")
def encoder():
    return get_text_encoder()


def test_fridge_matches_refrigerator_not_sofa(encoder):
    memory = ObjectMemory(encoder, match_threshold=0.8)
    fridge = memory.add("refrigerator", 3.0, 1.0, 0.7, step=10)
    memory.add("sofa", -2.0, 4.0, 0.9, step=30)
    hits = memory.query("fridge")
    assert [h.entry_id for h in hits] == [fridge.entry_id]
    assert memory.query("sofa")[0].label == "sofa"
    assert memory.query("bathtub") == []
    sims = memory.similarities("fridge")
    assert sims[fridge.entry_id] > 0.8 > max(v for k, v in sims.items() if k != fridge.entry_id)


def test_query_orders_by_similarity_times_score(encoder):
    memory = ObjectMemory(encoder, match_threshold=0.8)
    weak = memory.add("refrigerator", 0.0, 0.0, 0.35)
    strong = memory.add("refrigerator", 6.0, 0.0, 0.9)
    other = memory.add("fridge", -6.0, 0.0, 0.5)
    assert [e.entry_id for e in memory.query("refrigerator")] == [strong.entry_id, other.entry_id, weak.entry_id]


def test_nearby_sightings_merge(encoder):
    memory = ObjectMemory(encoder, merge_radius_m=1.0)
    first = memory.add("Refrigerator ", 2.0, 0.0, 0.5, step=3)
    same = memory.add("refrigerator", 2.6, 0.0, 0.8, step=9)
    assert same is first and len(memory) == 1
    same = memory.add("refrigerator", 2.3, 0.9, 0.6, step=5)
    assert same is first
    assert first.count == 3
    assert first.x == pytest.approx((2.0 + 2.6 + 2.3) / 3)
    assert first.y == pytest.approx(0.3)
    assert first.score == pytest.approx(0.8)
    assert (first.first_step, first.last_step) == (3, 9)
    far = memory.add("refrigerator", 6.0, 0.0, 0.6)
    other_label = memory.add("sink", 2.0, 0.0, 0.6)
    assert len({first.entry_id, far.entry_id, other_label.entry_id}) == 3
    assert memory.add("refrigerator", 2.0, 0.0, 0.1) is None  # not confident: not stored
    assert first.count == 3


def test_rejected_entry_is_not_offered_again_even_when_seen_again(encoder):
    memory = ObjectMemory(encoder)
    entry = memory.add("toilet", 1.0, 1.0, 0.6)
    assert memory.query("toilet") == [entry]
    memory.mark_rejected(entry)
    assert memory.query("toilet") == []
    again = memory.add("toilet", 1.2, 1.0, 0.95)  # the same false positive, seen once more
    assert again is entry and again.rejected
    assert memory.query("toilet") == []
    elsewhere = memory.add("toilet", 8.0, 1.0, 0.5)
    assert memory.query("toilet") == [elsewhere]
    with pytest.raises(KeyError):
        memory.mark_rejected(99)
    memory.clear_rejection(entry)  # rejected for one goal only: offered again
    assert memory.query("toilet") == [again, elsewhere] and not entry.rejected
    with pytest.raises(KeyError):
        memory.clear_rejection(99)


def test_team_merge_and_round_trip(encoder):
    a = ObjectMemory(encoder)
    b = ObjectMemory(encoder)
    a.add("refrigerator", 2.0, 0.0, 0.6, step=1)
    rejected = a.add("bed", 5.0, 5.0, 0.7, step=2)
    a.mark_rejected(rejected)
    b.add("refrigerator", 2.4, 0.0, 0.9, step=4)
    b.add("sofa", -3.0, 0.0, 0.8, step=6)
    b.add("bed", 5.3, 5.0, 0.9, step=7)
    b.merge(a)
    assert len(b) == 3
    fridge = b.query("fridge")[0]
    assert fridge.count == 2 and fridge.x == pytest.approx(2.2) and fridge.score == pytest.approx(0.9)
    assert fridge.first_step == 1 and fridge.last_step == 4
    assert b.query("bed") == []  # a teammate's rejection carries over
    restored = ObjectMemory.from_dict(json.loads(json.dumps(b.to_dict())), encoder)
    assert [e.to_dict() for e in restored.entries] == [e.to_dict() for e in b.entries]
    assert restored.query("fridge")[0].entry_id == fridge.entry_id
    new = restored.add("lamp", 9.0, 9.0, 0.5)
    assert new.entry_id not in {e.entry_id for e in b.entries}
    assert restored.labels_near(2.0, 0.0, 1.0) == ["refrigerator"]


def test_bad_input(encoder):
    memory = ObjectMemory(encoder)
    with pytest.raises(ValueError):
        memory.add("", 0.0, 0.0, 0.5)
    with pytest.raises(ValueError):
        memory.add("cup", float("nan"), 0.0, 0.5)
    with pytest.raises(ValueError):
        memory.add("cup", 0.0, 0.0, 1.5)
    with pytest.raises(ValueError):
        memory.query("  ")
    with pytest.raises(ValueError):
        ObjectMemory(encoder, merge_radius_m=0.0)
    with pytest.raises(ValueError):
        ObjectMemory.from_dict({"version": 99}, encoder)
    assert len(memory) == 0


def test_head_noun_of_a_description_picks_the_named_object_not_the_relation():
    class Words:
        """Every distinct text is its own orthogonal direction: only identical texts match."""

        def __init__(self):
            self.index: dict[str, int] = {}

        def encode(self, texts):
            import numpy as np

            items = [texts] if isinstance(texts, str) else texts
            out = np.zeros((len(items), 64), np.float32)
            for k, t in enumerate(items):
                out[k, self.index.setdefault(t, len(self.index))] = 1.0
            return out[0] if isinstance(texts, str) else out

    from goalvlm.memory import ObjectMemory

    mem = ObjectMemory(Words(), match_threshold=0.99)
    fridge = mem.add("refrigerator", 1.0, 2.0, 0.8)
    mem.add("washing machine", 4.0, 2.0, 0.9)
    goal = "the small silver refrigerator next to the washing machine in the laundry room"
    assert mem.query(goal) == []
    assert [e.entry_id for e in mem.query_head_noun(goal)] == [fridge.entry_id]
    mem.mark_rejected(fridge)
    assert [e.label for e in mem.query_head_noun(goal)] == ["washing machine"]
    assert mem.query_head_noun("the blue vase on the table") == []


def test_of_several_remembered_instances_a_description_picks_the_one_beside_what_it_names(encoder):
    mem = ObjectMemory(encoder, relation_radius_m=2.0)
    brightest = mem.add("ceiling light", 0.0, 0.0, 0.95)
    beside_bed = mem.add("ceiling light", 6.0, 0.0, 0.6)
    mem.add("bed", 7.2, 0.8, 0.9)
    mem.add("bed", 0.0, 9.0, 0.9)  # another bed, far from both lights
    goal = "the gold ceiling light next to the bed in the bedroom"
    assert [e.entry_id for e in mem.query_head_noun(goal)] == [beside_bed.entry_id, brightest.entry_id]
    # with nothing the description names nearby, the best-scored instance comes first
    assert mem.query_head_noun("the gold ceiling light next to the sofa")[0].entry_id == brightest.entry_id
    mem.mark_rejected(beside_bed)
    assert [e.entry_id for e in mem.query_head_noun(goal)] == [brightest.entry_id]
    with pytest.raises(ValueError):
        ObjectMemory(encoder, relation_radius_m=0.0)


def test_of_several_remembered_books_a_description_walks_first_to_the_one_of_its_colour(encoder):
    mem = ObjectMemory(encoder, relation_radius_m=2.0)
    red = mem.add("book", 0.0, 0.0, 0.9, colour=(170, 30, 30))  # ~100 from the named yellow
    yellow = mem.add("book", 5.0, 0.0, 0.5, colour=(200, 175, 45))  # ~35: the survey's yellow is brighter
    unseen = mem.add("book", 9.0, 0.0, 0.8)  # remembered without an image: no colour, no penalty
    for x in (0.5, 5.5, 9.5):
        mem.add("bookshelf", x, 0.5, 0.9)
    goal = "the yellow book on the bookshelf in the bedroom"
    assert [e.entry_id for e in mem.query_head_noun(goal)] == [red.entry_id, unseen.entry_id, yellow.entry_id]
    ranked = mem.head_noun_ranked(goal, colour_weight=0.01)
    assert [e.entry_id for _, e in ranked] == [unseen.entry_id, yellow.entry_id, red.entry_id]
    # a weight is a trade: a slight colour preference does not outweigh a much better detection
    assert mem.head_noun_ranked(goal, colour_weight=0.001)[0][1].entry_id == red.entry_id
    # the named labels still come first: a red book by the bookshelf beats a yellow one without
    alone = mem.add("book", 20.0, 0.0, 0.6, colour=(210, 185, 40))
    assert mem.head_noun_ranked(goal, colour_weight=0.01)[-1][1].entry_id == alone.entry_id
    # a description without a colour the tables know ranks by score as before
    plain = "the natural wood book on the bookshelf in the bedroom"
    assert mem.head_noun_ranked(plain, colour_weight=0.01) == mem.head_noun_ranked(plain)
    with pytest.raises(ValueError):
        mem.head_noun_ranked(goal, colour_weight=-0.1)


def test_an_entrys_colour_is_the_mean_of_its_sightings_and_survives_merge_and_round_trip(encoder):
    mem = ObjectMemory(encoder)
    entry = mem.add("mug", 1.0, 1.0, 0.6, colour=(200, 40, 40))
    assert mem.add("mug", 1.2, 1.0, 0.7) is entry and entry.colour == (200.0, 40.0, 40.0)  # no image: kept
    mem.add("mug", 1.1, 1.0, 0.7, colour=(100, 40, 40), count=3)
    assert entry.colour_count == 4 and entry.colour == pytest.approx((125.0, 40.0, 40.0))
    team = ObjectMemory(encoder)
    team.add("mug", 1.0, 1.1, 0.5, colour=(125, 40, 40), count=4)
    team.merge(mem)
    (merged,) = team.entries
    assert merged.colour_count == 8 and merged.colour == pytest.approx((125.0, 40.0, 40.0))
    back = ObjectMemory.from_dict(json.loads(json.dumps(team.to_dict())), encoder)
    assert back.entries[0].colour == pytest.approx(merged.colour) and back.entries[0].colour_count == 8
    for bad in ((300, 0, 0), (1, 2), (float("nan"), 0, 0)):
        with pytest.raises(ValueError):
            mem.add("mug", 0.0, 0.0, 0.5, colour=bad)
