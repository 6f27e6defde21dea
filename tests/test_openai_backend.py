"""The ``openai`` reasoner against a small local server speaking the OpenAI chat-completions protocol (a
stand-in for an external vLLM / Ollama endpoint), and the shared prompt-chain parser."""

from __future__ import annotations

import json
from collections import deque

import httpx
import numpy as np
import pytest
from _serving import BackgroundServer, reasoner_app_factory
from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse
from goalvlm.backends import make_reasoner, prompt_chain
from goalvlm.backends.openai_chat import OpenAIReasoner
from goalvlm.backends.prompt_chain import MalformedReply, build_messages, parse_reply, parse_stage_reply
from goalvlm.config import GoalVLMConfig, ReasonerConfig
from goalvlm.perception import BackendUnavailable, FrontierQuery, ReasonRequest

GOOD = {
    "caption": "A kitchen with a stove.",
    "room_type": "kitchen",
    "room_probabilities": {"kitchen": 0.7, "dining room": 0.2, "hallway": 0.1},
    "gate": 0.8,
    "frontier_scores": {"1": 3.0, "2": 1.0},
}


class FakeChatEndpoint:
    """Answers each POST /v1/chat/completions with the next scripted reply and records the requests."""

    def __init__(self) -> None:
        self.replies: deque = deque()
        self.requests: list[dict] = []
        self.app = FastAPI()

        @self.app.post("/v1/chat/completions")
        async def complete(request: Request):
            body = await request.json()
            self.requests.append(body)
            reply = self.replies.popleft() if self.replies else json.dumps(GOOD)
            if isinstance(reply, int):
                return JSONResponse({"error": {"message": "overloaded"}}, status_code=reply)
            return {
                "id": "chatcmpl-test", "object": "chat.completion", "model": body["model"],
                "choices": [{"index": 0, "finish_reason": "stop", "message": {"role": "assistant", "content": reply}}],
            }


@pytest.fixture(scope="module")
def endpoint():
    fake = FakeChatEndpoint()
    with BackgroundServer(fake.app) as url:
        fake.url = url + "/v1"
        yield fake


@pytest.fixture
def chat(endpoint):
    endpoint.replies.clear()
    endpoint.requests.clear()
    return endpoint


def _request(rgb: bool = True) -> ReasonRequest:
    image = np.full((32, 48, 3), (180, 40, 40), np.uint8) if rgb else None
    frontiers = [FrontierQuery(1, 2.0, 0.3, ["stove"]), FrontierQuery(2, 4.0, -1.2)]
    return ReasonRequest(goal="refrigerator", frontiers=frontiers, rgb=image, visible_labels=["sink"])


def test_valid_reply_is_parsed_and_the_image_goes_as_a_data_url(chat):
    reasoner = OpenAIReasoner(base_url=chat.url, model="SpaceOM", timeout_s=5)
    result = reasoner.reason(_request())
    assert (result.backend, result.degraded, result.room_type) == ("openai", False, "kitchen")
    assert result.frontier_scores == pytest.approx({1: 0.75, 2: 0.25})
    assert result.gate == 0.8 and result.caption == "A kitchen with a stove."
    (sent,) = chat.requests
    assert sent["model"] == "SpaceOM" and sent["response_format"] == {"type": "json_object"}
    parts = sent["messages"][1]["content"]
    urls = [p["image_url"]["url"] for p in parts if p["type"] == "image_url"]
    assert len(urls) == 1 and urls[0].startswith("data:image/jpeg;base64,")
    text = next(p["text"] for p in parts if p["type"] == "text")
    assert "refrigerator" in text and "frontier 1" in text and "stove" in text


def test_one_retry_on_malformed_output(chat):
    chat.replies.extend(["Sure! The fridge is probably in the kitchen.", json.dumps(GOOD)])
    result = OpenAIReasoner(base_url=chat.url).reason(_request())
    assert not result.degraded and result.room_type == "kitchen"
    assert len(chat.requests) == 2
    retry_text = chat.requests[1]["messages"][1]["content"][-1]["text"]
    assert "could not be used" in retry_text and "no JSON object" in retry_text


def test_still_malformed_after_the_retry_degrades_with_the_reason(chat):
    missing_frontier = dict(GOOD, frontier_scores={"1": 1.0})
    chat.replies.extend(["{not json", json.dumps(missing_frontier)])
    result = OpenAIReasoner(base_url=chat.url).reason(_request())
    assert result.degraded and "lacks frontier ids [2]" in result.reason
    assert result.frontier_scores == {1: 0.5, 2: 0.5}
    assert len(chat.requests) == 2


def test_chain_mode_runs_the_four_stages_in_order(chat):
    chat.replies.extend([
        json.dumps({"caption": "A kitchen."}),
        json.dumps({"room_type": "kitchen", "room_probabilities": {"kitchen": 0.9, "bedroom": 0.1}}),
        json.dumps({"gate": 0.3}),
        json.dumps({"frontier_scores": [{"id": 1, "score": 0.2}, {"id": 2, "score": 0.6}]}),
    ])
    result = OpenAIReasoner(base_url=chat.url, mode="chain").reason(_request())
    assert not result.degraded
    assert (result.caption, result.room_type, result.gate) == ("A kitchen.", "kitchen", 0.3)
    assert result.frontier_scores == pytest.approx({1: 0.25, 2: 0.75})
    texts = [r["messages"][1]["content"][-1]["text"] for r in chat.requests]
    assert [t.split("\n")[0] for t in texts] == ["Step 1 -- scene caption.", "Step 2 -- room type.",
                                                 "Step 3 -- perception gating.", "Step 4 -- frontier ranking."]
    assert "Scene caption: A kitchen." in texts[1] and "Room type: kitchen." in texts[2]


def test_endpoint_errors_raise_backend_unavailable(chat):
    chat.replies.append(503)
    with pytest.raises(BackendUnavailable, match="HTTP 503"):
        OpenAIReasoner(base_url=chat.url).reason(_request())
    with pytest.raises(BackendUnavailable, match="chat endpoint"):
        OpenAIReasoner(base_url="http://127.0.0.1:9/v1", timeout_s=0.5).reason(_request())


def test_served_by_the_reasoner_server_with_the_degraded_flag(chat):
    chat.replies.extend(["nope", "still nope"])
    app = reasoner_app_factory()(GoalVLMConfig(), reasoner=OpenAIReasoner(base_url=chat.url))
    with BackgroundServer(app) as url:
        body = {"goal": "mug", "frontiers": [{"frontier_id": 7, "distance_m": 1.0, "bearing_rad": 0.0}]}
        resp = httpx.post(url + "/v1/reason", json=body, timeout=10)
    data = resp.json()
    assert resp.status_code == 200 and data["degraded"] and data["backend"] == "openai"
    assert "malformed" in data["reason"] and data["frontier_scores"] == [{"frontier_id": 7, "score": 1.0}]


def test_registry_passes_the_config():
    cfg = ReasonerConfig(backend="openai", openai_base_url="http://127.0.0.1:1/v1", openai_model="m",
                         chain_mode="chain", openai_api_key="k")
    reasoner = make_reasoner(cfg)
    assert isinstance(reasoner, OpenAIReasoner) and reasoner.mode == "chain" and reasoner.model == "m"


# --- the shared parser ---------------------------------------------------------------------------------------------


def test_parse_reply_tolerates_fences_and_prose_and_normalises():
    reply = dict(GOOD, room_type="Kitchen", frontier_scores={"1": 1, "2": 1, "99": 5})
    text = "Here you go:\n```json\n" + json.dumps(reply) + "\n```"
    result = parse_reply(text, _request(), backend="x")
    assert result.room_type == "kitchen" and result.backend == "x"
    assert result.frontier_scores == {1: 0.5, 2: 0.5}  # unknown id 99 dropped
    assert sum(result.room_probabilities.values()) == pytest.approx(1.0)


@pytest.mark.parametrize(
    "reply, message",
    [
        ("", "empty"),
        ("[1, 2]", "no JSON object"),
        (json.dumps(dict(GOOD, gate=1.5)), "gate"),
        (json.dumps(dict(GOOD, frontier_scores={"1": -1, "2": 1})), "finite and >= 0"),
        (json.dumps(dict(GOOD, frontier_scores={"1": 0, "2": 0})), "all zero"),
        (json.dumps({k: v for k, v in GOOD.items() if k != "caption"}), "caption"),
    ],
)
def test_parse_reply_rejects_malformed_output(reply, message):
    with pytest.raises(MalformedReply, match=message):
        parse_reply(reply, _request())


def test_build_messages_stages_and_image_modes():
    req = _request()
    for stage in (*prompt_chain.STAGES, "all"):
        messages = build_messages(req, stage, image="placeholder")
        kinds = [p["type"] for p in messages[1]["content"]]
        assert kinds[-1] == "text"
        assert ("image" in kinds) == prompt_chain.stage_takes_image(stage)
    assert [p["type"] for p in build_messages(req, "all", image="none")[1]["content"]] == ["text"]
    no_image = build_messages(_request(rgb=False), "all")[1]["content"]
    assert [p["type"] for p in no_image] == ["text"] and "No camera image" in no_image[0]["text"]
    with pytest.raises(ValueError, match="stage"):
        build_messages(req, "dance")
    assert parse_stage_reply('{"gate": 0.25}', "gate", req) == {"gate": 0.25}
