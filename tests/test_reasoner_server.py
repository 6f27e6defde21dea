"""The reasoner server over real uvicorn on 127.0.0.1, with the embedded ``prior`` backend."""

from __future__ import annotations

import json

import httpx
import numpy as np
import pytest
from _serving import BackgroundServer, b64, reasoner_app_factory, wait_ready
from goalvlm import api
from goalvlm.backends import UnknownBackend
from goalvlm.backends.openai_chat import OpenAIReasoner
from goalvlm.backends.prior import PriorReasoner
from goalvlm.clients import ReasonerClient
from goalvlm.config import GoalVLMConfig
from goalvlm.perception import FrontierQuery, ReasonRequest
from pydantic import ValidationError

LIMIT_MB = 0.5


@pytest.fixture(scope="module")
def server():
    cfg = GoalVLMConfig.load(reasoner={"backend": "prior", "max_body_mb": LIMIT_MB})
    app = reasoner_app_factory()(cfg)
    with BackgroundServer(app) as url:
        wait_ready(url)
        yield url


def _request() -> ReasonRequest:
    return ReasonRequest(
        goal="refrigerator",
        frontiers=[FrontierQuery(4, 2.0, 0.5, ["stove", "sink"]), FrontierQuery(8, 3.0, -1.0, ["bed"]),
                   FrontierQuery(9, 1.5, 3.0, [])],
        visible_labels=["sofa", "tv"],
        history=["explored the hallway"],
    )


def _body(**change) -> dict:
    body = api.encode_reason_request(_request()).model_dump(exclude_none=True)
    body.update(change)
    return body


def _post(url: str, body, **kwargs) -> httpx.Response:
    if isinstance(body, dict):
        return httpx.post(url + "/v1/reason", json=body, timeout=30, **kwargs)
    return httpx.post(url + "/v1/reason", content=body, timeout=30, **kwargs)


def test_health_ready_metrics(server):
    assert httpx.get(server + "/health").json() == {"status": "ok", "service": "reasoner"}
    assert httpx.get(server + "/ready").json() == {"ready": True, "backend": "prior"}
    _post(server, _body())
    text = httpx.get(server + "/metrics").text
    assert 'goalvlm_http_requests_total{path="/v1/reason",service="reasoner",status="200"}' in text


def test_answer_over_http_equals_the_in_process_prior(server):
    local = PriorReasoner().reason(_request())
    with ReasonerClient(server) as client:
        remote = client.reason(_request())
    assert remote.backend == "prior" and not remote.degraded
    assert remote.room_type == local.room_type == "living room"
    assert remote.frontier_scores == pytest.approx(local.frontier_scores)
    assert sum(remote.frontier_scores.values()) == pytest.approx(1.0)
    assert max(remote.frontier_scores, key=remote.frontier_scores.get) == 4  # next to the stove and sink
    assert remote.caption == local.caption and remote.gate == pytest.approx(local.gate)


def test_an_image_is_accepted(server):
    rgb = np.full((48, 64, 3), 120, np.uint8)
    with ReasonerClient(server) as client:
        result = client.reason(ReasonRequest(goal="sofa", frontiers=[FrontierQuery(0, 1.0, 0.0)], rgb=rgb))
    assert result.frontier_scores == {0: pytest.approx(1.0)}


def test_no_frontiers_still_answers_room_and_gate(server):
    resp = _post(server, _body(frontiers=[]))
    assert resp.status_code == 200
    data = resp.json()
    assert data["frontier_scores"] == [] and 0.0 <= data["gate"] <= 1.0 and data["room_type"] == "living room"


@pytest.mark.parametrize(
    "change, status, message",
    [
        ({"goal": ""}, 422, "goal"),
        ({"goal": "   "}, 422, "goal"),
        ({"frontiers": [{"frontier_id": i, "distance_m": 1.0, "bearing_rad": 0.0} for i in range(5)]}, 422,
         "at most 4"),
        ({"frontiers": [{"frontier_id": 1, "distance_m": 1.0, "bearing_rad": 0.0}] * 2}, 422, "unique"),
        ({"frontiers": [{"frontier_id": 1, "distance_m": -2.0, "bearing_rad": 0.0}]}, 422, "distance_m"),
        ({"image": b64(b"GIF89a not really")}, 400, "not a PNG or JPEG"),
        ({"image": ""}, 422, "image"),
        ({"backend": "openai"}, 400, "not served here"),
        ({"visible_labels": ["chair", ""]}, 422, "visible_labels"),
    ],
)
def test_bad_requests(server, change, status, message):
    resp = _post(server, _body(**change))
    assert resp.status_code == status, resp.text
    assert message in json.dumps(resp.json()["detail"])


def test_malformed_json_and_non_finite_numbers_are_422(server):
    headers = {"content-type": "application/json"}
    assert _post(server, b'{"goal": "chair", "frontiers": [}', headers=headers).status_code == 422
    nan = b'{"goal": "chair", "frontiers": [{"frontier_id": 1, "distance_m": NaN, "bearing_rad": 0}]}'
    resp = _post(server, nan, headers=headers)
    assert resp.status_code == 422 and "distance_m" in json.dumps(resp.json()["detail"])


def test_body_over_the_limit_is_413(server):
    resp = _post(server, {"goal": "chair", "image": "A" * int(LIMIT_MB * 1024 * 1024 + 1)})
    assert resp.status_code == 413
    assert httpx.get(server + "/health").status_code == 200


def test_unknown_backend_is_refused_at_startup():
    with pytest.raises(ValidationError, match=r"reasoner\.backend\n  Input should be 'prior', 'openai'"):
        GoalVLMConfig.load(reasoner={"backend": "gpt5"})  # the config refuses the name
    cfg = GoalVLMConfig()
    cfg.reasoner.backend = "gpt5"  # type: ignore[assignment]  # assignment is not validated: the app still checks
    with pytest.raises(UnknownBackend, match="unknown reasoner backend 'gpt5'"):
        reasoner_app_factory()(cfg)


def test_an_unreachable_chat_endpoint_is_503():
    dead = OpenAIReasoner(base_url="http://127.0.0.1:9/v1", timeout_s=0.5)  # port 9 (discard): nothing listens
    app = reasoner_app_factory()(GoalVLMConfig(), reasoner=dead)
    with BackgroundServer(app) as url:
        resp = _post(url, _body())
        assert resp.status_code == 503 and "chat endpoint" in resp.json()["detail"]


def test_transformers_backend_served_end_to_end(tmp_path):
    """A tiny random Qwen2.5-VL checkpoint behind the server: random text is never valid JSON, so the
    answer is a 200 flagged degraded with uniform scores -- never a 500."""
    from goalvlm.backends.qwen_vl import QwenVLReasoner
    from test_qwen_vl_backend import build_tiny_qwen_checkpoint

    checkpoint = build_tiny_qwen_checkpoint(tmp_path / "tiny-qwen")
    # a dozen new tokens: random weights would otherwise babble the full 256 twice (answer + repair retry)
    app = reasoner_app_factory()(GoalVLMConfig(), reasoner=QwenVLReasoner(str(checkpoint), "cpu", max_new_tokens=12))
    rgb = np.random.default_rng(1).integers(0, 256, (60, 100, 3), dtype=np.uint8)
    request = ReasonRequest(goal="mug", frontiers=[FrontierQuery(2, 1.0, 0.0, ["sink"]), FrontierQuery(5, 3.0, 1.0)],
                            rgb=rgb)
    with BackgroundServer(app) as url, ReasonerClient(url, timeout_s=120) as client:
        wait_ready(url, timeout_s=120)
        result = client.reason(request)
    assert result.backend == "transformers" and result.degraded and "malformed" in result.reason
    assert result.frontier_scores == pytest.approx({2: 0.5, 5: 0.5})
