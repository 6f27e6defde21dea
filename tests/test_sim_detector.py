import numpy as np
import pytest
from goalvlm.perception import Detector, GroundTruth, InstanceInfo
from goalvlm.sim.detector import SimDetector, SimDetectorParams, _seed_words
from goalvlm.text import get_text_encoder

H, W = 120, 160


@pytest.fixture(scope="module")
def encoder():
    return get_text_encoder()


@pytest.fixture(scope="module")
def detector(encoder):
    return SimDetector(encoder=encoder, seed=0)


def _frame(objects, background_depth=4.0):
    """``objects``: (instance id, category, description, (y0, y1, x0, x1), depth)."""
    ids = np.zeros((H, W), np.int32)
    depth = np.full((H, W), background_depth, np.float32)
    instances = {}
    for iid, category, description, (y0, y1, x0, x1), d in objects:
        ids[y0:y1, x0:x1] = iid
        depth[y0:y1, x0:x1] = d
        instances[iid] = InstanceInfo(iid, category, description)
    return GroundTruth(ids, instances, depth)


def _instance_of(detection, gt):
    values, counts = np.unique(gt.instance_ids[detection.mask], return_counts=True)
    keep = values > 0
    return int(values[keep][counts[keep].argmax()])


def test_implements_the_detector_protocol(detector):
    assert isinstance(detector, Detector)
    assert detector.name == "sim"


def test_clearly_visible_refrigerator_is_found_as_refrigerator_and_fridge(detector):
    for prompt in ("refrigerator", "fridge"):
        found = 0
        for shift in range(10):  # ten slightly different views
            box = (10 + shift, 110, 40 + shift, 100 + shift)
            gt = _frame([(7, "refrigerator", "the white refrigerator in the kitchen", box, 2.0)])
            dets = detector.detect(None, [prompt], 0.3, gt)
            assert all(d.prompt == prompt and d.label == prompt for d in dets)
            if dets:
                found += 1
                d = dets[0]
                assert d.score > 0.7
                truth = gt.instance_ids == 7
                iou = (d.mask & truth).sum() / (d.mask | truth).sum()
                assert iou > 0.85
                ys, xs = np.nonzero(d.mask)
                assert d.box == (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)
        assert found >= 8, f"{prompt}: found in {found} of 10 views"


def test_tiny_far_object_is_missed(encoder):
    gt = _frame([(3, "mug", "a red mug on the counter", (60, 62, 80, 83), 7.0)])
    for seed in range(20):
        assert SimDetector(encoder=encoder, seed=seed).detect(None, ["mug"], 0.3, gt) == []
    # the same mug up close is found
    near = _frame([(3, "mug", "a red mug on the counter", (40, 80, 60, 100), 1.0)])
    assert sum(bool(SimDetector(encoder=encoder, seed=s).detect(None, ["mug"], 0.3, near)) for s in range(20)) >= 12


def test_structure_and_agents_are_never_detected(detector):
    ids = np.zeros((H, W), np.int32)
    ids[20:100, 20:140] = -1  # another agent filling the view
    gt = GroundTruth(ids, {-1: InstanceInfo(-1, "robot"), 0: InstanceInfo(0, "wall")}, np.full((H, W), 1.5))
    assert detector.detect(None, ["robot", "wall", "drone"], 0.0, gt) == []


CATEGORIES = ["refrigerator", "mug", "cup", "sofa", "armchair", "bed", "tv", "mirror", "book", "toilet", "sink",
              "plant", "lamp", "picture", "oven", "bathtub"]
SIMILAR = {("cup", "mug"), ("mug", "cup"), ("sofa", "armchair"), ("armchair", "sofa")}


def _random_frames(n, seed):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        objects = []
        for iid in range(1, int(rng.integers(2, 6)) + 1):
            category = CATEGORIES[int(rng.integers(len(CATEGORIES)))]
            h, w = int(rng.integers(20, 60)), int(rng.integers(20, 70))
            y, x = int(rng.integers(0, H - h)), int(rng.integers(0, W - w))
            colour = ("red", "blue", "white", "grey")[int(rng.integers(4))]
            objects.append((iid, category, f"the {colour} {category}", (y, y + h, x, x + w),
                            float(rng.uniform(1.0, 4.0))))
        yield _frame(objects, background_depth=5.0)


def test_defaults_miss_true_instances_and_confuse_similar_concepts(detector):
    """At the defaults the detector is not an oracle: over a seeded batch of frames with well visible
    objects it misses some true instances and fires on similar concepts above tau_det = 0.30."""
    visible = missed = similar_fp = unrelated_fp = true_positive = 0
    for gt in _random_frames(150, seed=1):
        dets = detector.detect(None, CATEGORIES, 0.3, gt)
        hits = {(d.prompt, _instance_of(d, gt)) for d in dets}
        for d in dets:
            category = gt.instances[_instance_of(d, gt)].category
            if category == d.prompt:
                true_positive += 1
            elif (d.prompt, category) in SIMILAR:
                similar_fp += 1
                assert d.score >= 0.3
            else:
                unrelated_fp += 1
        for iid, info in gt.instances.items():
            if (gt.instance_ids == iid).sum() >= 200:  # at least ~1 % of the frame visible
                visible += 1
                missed += (info.category, iid) not in hits
    assert visible > 300
    assert 0.02 * visible < missed < 0.4 * visible, (missed, visible)
    assert similar_fp >= 5, similar_fp
    assert true_positive > 3 * (similar_fp + unrelated_fp)  # imperfect, but a detector, not noise


def test_description_prompt_prefers_the_described_instance(encoder):
    red = "the red armchair next to the window in the living room"
    blue = "the blue armchair by the tv in the bedroom"
    wins = 0
    for seed in range(20):
        gt = _frame([(1, "armchair", red, (20, 90, 10, 70), 2.5), (2, "armchair", blue, (20, 90, 90, 150), 2.5)])
        scores = {_instance_of(d, gt): d.score for d in SimDetector(encoder=encoder, seed=seed).detect(
            None, [red], 0.0, gt)}
        wins += scores.get(1, 0.0) > scores.get(2, 0.0)
    assert wins >= 15


def test_deterministic_and_independent_of_other_prompts(encoder):
    frames = list(_random_frames(20, seed=5))

    def run(detector, prompts):
        out = []
        for gt in frames:
            out.append([(d.prompt, round(d.score, 9), d.box, d.mask.sum())
                        for d in detector.detect(None, prompts, 0.3, gt) if d.prompt == "sofa"])
        return out

    a = run(SimDetector(encoder=encoder, seed=4), ["sofa"])
    assert a == run(SimDetector(encoder=encoder, seed=4), ["sofa"])
    assert a == run(SimDetector(encoder=encoder, seed=4), ["bed", "sofa", "mug"])
    assert a != run(SimDetector(encoder=encoder, seed=5), ["sofa"])
    # the threshold only filters: it does not change the draw
    detector = SimDetector(encoder=encoder, seed=4)
    for gt in frames:
        low = [(d.prompt, d.score, d.box) for d in detector.detect(None, CATEGORIES, 0.05, gt)]
        high = [(d.prompt, d.score, d.box) for d in detector.detect(None, CATEGORIES, 0.3, gt)]
        assert high == [item for item in low if item[1] >= 0.3]


def test_kept_similarities_and_biases_give_what_a_fresh_detector_gives(encoder):
    # frames revisited in another order, with two prompt lists: the caches (text similarities per visible
    # set, biases per instance, prompt hashes) must not change a single score
    frames = list(_random_frames(10, seed=9))
    # the same categories in the same places, described differently: a different visible set
    frames += [_frame([(1, "sofa", f"the {colour} sofa", (20, 80, 10, 90), 2.0),
                       (2, "mug", "a mug", (30, 50, 100, 120), 1.5)]) for colour in ("red", "blue")]
    lists = [CATEGORIES, ["the red sofa", "the red mug on the table", "bed"]]
    warm = SimDetector(encoder=encoder, seed=2)

    def answer(detector, gt, prompts):
        return [(d.prompt, d.score, d.box, d.mask.tobytes()) for d in detector.detect(None, prompts, 0.05, gt)]

    for k in [*range(12), *reversed(range(12)), 3, 3, 7, 10, 11]:
        prompts = lists[k % 2 or k >= 10]
        assert answer(warm, frames[k], prompts) == answer(SimDetector(encoder=encoder, seed=2), frames[k], prompts)


def test_seed_words_seed_the_same_stream_as_the_list_of_ints():
    # the per-frame streams are seeded from precomputed words: a different split would change every draw
    for values in ([0, 2, 2**64 - 1, 5], [7, 3, 0, 2**40], [2**70 + 3, 1, 2, 3]):
        expected = np.random.default_rng(values).random(6)
        assert np.array_equal(np.random.default_rng(_seed_words(*values)).random(6), expected)
    assert not np.array_equal(np.random.default_rng(_seed_words(0, 2, 5)).random(6),
                              np.random.default_rng(_seed_words(0, 2, 6)).random(6))
    with pytest.raises(ValueError, match=">= 0"):
        _seed_words(1, -2)


def test_parameters_are_named_and_validated(encoder):
    params = SimDetectorParams()
    assert params.difficulty_of("mirror") < 0.6
    assert params.difficulty_of("Picture_Frame") == params.difficulty["picture frame"]
    assert params.difficulty_of("tall mirror") == params.difficulty["mirror"]
    assert params.difficulty_of("refrigerator") == 1.0
    assert all(field.description for field in SimDetectorParams.model_fields.values())
    with pytest.raises(ValueError):
        SimDetectorParams(miss_rate=1.5)
    with pytest.raises(ValueError):
        SimDetector(SimDetectorParams(spurious_score_low=0.5, spurious_score_high=0.4), encoder=encoder)
    # a perfectly clean detector is one parameter set away, so the noise model is what makes it imperfect
    clean = SimDetector(SimDetectorParams(miss_rate=0, hard_miss_gain=0, spurious_rate=0, instance_bias_std=0,
                                          frame_noise_std=0, mask_jitter_px=0), encoder=encoder)
    gt = _frame([(4, "bed", "the white bed", (20, 100, 20, 140), 2.0)])
    (d,) = clean.detect(None, ["bed"], 0.3, gt)
    assert np.array_equal(d.mask, gt.instance_ids == 4)


def test_bad_requests_raise_clear_errors(detector):
    gt = _frame([(1, "bed", "", (10, 50, 10, 50), 2.0)])
    with pytest.raises(ValueError, match="ground_truth"):
        detector.detect(np.zeros((H, W, 3), np.uint8), ["bed"], 0.3, None)
    with pytest.raises(ValueError):
        detector.detect(None, ["bed", " "], 0.3, gt)
    with pytest.raises(ValueError):
        detector.detect(None, "bed", 0.3, gt)
    with pytest.raises(ValueError):
        detector.detect(None, ["bed"], 1.3, gt)
    with pytest.raises(ValueError):
        detector.detect(np.zeros((10, 10, 3), np.uint8), ["bed"], 0.3, gt)
    with pytest.raises(ValueError):
        detector.detect(None, ["bed"], 0.3, GroundTruth(gt.instance_ids, gt.instances, np.ones((5, 5))))
    with pytest.raises(ValueError):
        detector.detect(None, ["bed"], 0.3, GroundTruth(gt.instance_ids.astype(float), gt.instances))
    assert detector.detect(None, [], 0.3, gt) == []


def test_warmup_loads_the_text_encoder_before_the_first_request():
    det = SimDetector()
    assert det._encoder is None  # construction stays cheap
    det.warmup()
    assert det._encoder is not None
