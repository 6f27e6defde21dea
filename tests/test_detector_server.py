"""The detector server over real uvicorn on 127.0.0.1, with the simulator's detector as backend."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
import zlib

import httpx
import numpy as np
import pytest
from _serving import BackgroundServer, b64, detector_app_factory, free_port, scene, wait_ready
from goalvlm import api
from goalvlm.backends import UnknownBackend
from goalvlm.clients import DetectorClient
from goalvlm.codec import b64encode_image, encode_image
from goalvlm.config import GoalVLMConfig
from goalvlm.perception import BackendUnavailable
from goalvlm.sim.detector import SimDetector
from pydantic import ValidationError

LIMIT_MB = 1.0


@pytest.fixture(scope="module")
def server():
    cfg = GoalVLMConfig.load(detector={"backend": "sim", "max_body_mb": LIMIT_MB})
    app = detector_app_factory()(cfg)
    with BackgroundServer(app) as url:
        wait_ready(url)
        yield url


def _body(**change) -> dict:
    rgb, gt = scene()
    body = api.encode_detect_request(rgb, ["fridge", "couch"], 0.3, gt).model_dump(exclude_none=True)
    body.update(change)
    return body


def _post(url: str, body, **kwargs) -> httpx.Response:
    if isinstance(body, dict):
        return httpx.post(url + "/v1/detect", json=body, timeout=30, **kwargs)
    return httpx.post(url + "/v1/detect", content=body, timeout=30, **kwargs)


def test_health_ready_and_openapi(server):
    assert httpx.get(server + "/health").json() == {"status": "ok", "service": "detector"}
    assert httpx.get(server + "/ready").json() == {"ready": True, "backend": "sim"}
    schema = httpx.get(server + "/openapi.json").json()
    assert "/v1/detect" in schema["paths"]
    assert set(schema["paths"]["/v1/detect"]["post"]["responses"]) >= {"200", "400", "413", "422", "503"}


def test_detections_over_http_equal_the_in_process_backend(server):
    rgb, gt = scene()
    prompts = ["fridge", "couch", "toilet", "piano"]
    local = SimDetector(seed=0).detect(rgb, prompts, 0.3, gt)
    assert local, "the scene should yield detections"
    with DetectorClient(server) as client:
        remote = client.detect(rgb, prompts, 0.3, gt)
    assert [(d.prompt, d.box, d.label) for d in remote] == [(d.prompt, d.box, d.label) for d in local]
    np.testing.assert_allclose([d.score for d in remote], [d.score for d in local], rtol=1e-6)
    for a, b in zip(remote, local, strict=True):
        np.testing.assert_array_equal(a.mask, b.mask)


def test_response_shape_and_timing(server):
    resp = _post(server, _body(prompts=["fridge", "piano"]))
    assert resp.status_code == 200
    data = api.DetectResponse.model_validate(resp.json())
    assert (data.width, data.height, data.backend) == (160, 120, "sim")
    assert [r.prompt for r in data.results] == ["fridge", "piano"]
    assert data.timing_ms.total_ms >= data.timing_ms.inference_ms >= 0


def test_jpeg_images_are_accepted(server):
    rgb, gt = scene()
    body = _body(image=b64(encode_image(rgb, "jpeg")))
    assert _post(server, body).status_code == 200


def test_concurrent_requests(server):
    statuses: list[int] = []

    def call() -> None:
        statuses.append(_post(server, _body()).status_code)

    threads = [threading.Thread(target=call) for _ in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert statuses == [200] * 6


# --- bad input: 4xx with a message, the server stays up ------------------------------------------------------------


@pytest.mark.parametrize(
    "change, status, message",
    [
        ({"image": ""}, 422, "image"),
        ({"image": b64(b"\x89PNG\r\n\x1a\n" + os.urandom(64))}, 400, "not a PNG or JPEG"),
        ({"image": b64(encode_image(np.zeros((20, 20, 3), np.uint8), "png")[:40])}, 400, "image"),
        ({"image": "%%% not base64 %%%"}, 400, "base64"),
        ({"prompts": []}, 422, "prompts"),
        ({"prompts": ["chair", ""]}, 422, "prompts"),
        ({"threshold": 2.0}, 422, "threshold"),
        ({"backend": "sam3"}, 400, "not served here"),
    ],
)
def test_bad_requests(server, change, status, message):
    resp = _post(server, _body(**change))
    assert resp.status_code == status, resp.text
    assert message in json.dumps(resp.json()["detail"])
    assert httpx.get(server + "/health").status_code == 200


def test_ground_truth_of_the_wrong_size_is_400(server):
    body = _body()
    body["ground_truth"]["instance_ids_png"] = b64encode_image(np.zeros((60, 80), np.uint16))
    resp = _post(server, body)
    assert resp.status_code == 400 and "instance ids are 80x60 but the image is 160x120" in resp.json()["detail"]
    body = _body()
    body["ground_truth"]["depth_f32"] = b64(zlib.compress(np.zeros((120, 161), "<f4").tobytes()))
    resp = _post(server, body)
    assert resp.status_code == 400 and "depth holds" in resp.json()["detail"]
    body = _body()
    del body["ground_truth"]["depth_f32"]
    body["ground_truth"]["depth_mm_png"] = b64encode_image(np.zeros((120, 161), np.uint16))
    resp = _post(server, body)
    assert resp.status_code == 400 and "depth is 161x120" in resp.json()["detail"]


def test_sim_backend_without_ground_truth_is_400(server):
    body = _body()
    del body["ground_truth"]
    resp = _post(server, body)
    assert resp.status_code == 400 and "ground_truth" in resp.json()["detail"]


def test_malformed_json_is_422(server):
    resp = _post(server, b'{"image": "abc", "prompts": [', headers={"content-type": "application/json"})
    assert resp.status_code == 422
    assert resp.json()["detail"][0]["type"] == "json_invalid"
    resp = _post(server, b"[1, 2, 3]", headers={"content-type": "application/json"})
    assert resp.status_code == 422


def test_body_over_the_limit_is_413_by_content_length_and_by_streamed_size(server):
    big = {"image": "A" * int(LIMIT_MB * 1024 * 1024 + 10), "prompts": ["chair"]}
    resp = _post(server, big)
    assert resp.status_code == 413 and "over the limit" in resp.json()["detail"]

    payload = json.dumps(big).encode()

    def chunks():  # no Content-Length: the server must count what arrives
        for i in range(0, len(payload), 64 * 1024):
            yield payload[i:i + 64 * 1024]

    resp = httpx.post(server + "/v1/detect", content=chunks(), headers={"content-type": "application/json"},
                      timeout=30)
    assert resp.status_code == 413
    assert httpx.get(server + "/health").status_code == 200


def test_metrics_count_requests_by_status(server):
    _post(server, _body(prompts=[]))
    text = httpx.get(server + "/metrics").text
    assert 'goalvlm_http_requests_total{path="/v1/detect",service="detector",status="422"}' in text
    assert 'goalvlm_backend_ready{service="detector"} 1.0' in text
    assert "goalvlm_backend_seconds_bucket" in text


# --- backend failures: 503 with a reason ------------------------------------------------------------------------------


class _OutageDetector:
    """A backend whose model host has gone away (what ``Sam3Detector`` raises when its batcher is closed)."""

    name = "flaky"

    def detect(self, rgb, prompts, threshold=0.3, ground_truth=None):
        raise BackendUnavailable("GPU worker lost")


def test_backend_failure_is_503_with_the_reason():
    app = detector_app_factory()(GoalVLMConfig(), detector=_OutageDetector())
    with BackgroundServer(app) as url:
        resp = _post(url, _body())
        assert resp.status_code == 503 and "GPU worker lost" in resp.json()["detail"]
        with DetectorClient(url, retries=1, backoff_s=0.01) as client, pytest.raises(BackendUnavailable, match="503"):
            client.detect(*scene()[:1], ["chair"])


def test_a_backend_that_fails_to_load_answers_503(tmp_path):
    cfg = GoalVLMConfig.load(detector={"backend": "sam3", "checkpoint": str(tmp_path / "missing")})
    app = detector_app_factory()(cfg)
    with BackgroundServer(app) as url:
        deadline = time.monotonic() + 30
        while "failed to load" not in httpx.get(url + "/ready").text and time.monotonic() < deadline:
            time.sleep(0.05)
        ready = httpx.get(url + "/ready")
        assert ready.status_code == 503 and "failed to load" in ready.json()["detail"]
        resp = _post(url, _body())
        assert resp.status_code == 503 and "failed to load" in resp.json()["detail"]
        assert httpx.get(url + "/health").status_code == 200


def test_unknown_backend_is_refused_at_startup():
    with pytest.raises(ValidationError, match=r"detector\.backend\n  Input should be 'sim', 'sam3' or 'http'"):
        GoalVLMConfig.load(detector={"backend": "yolo"})  # the config refuses the name
    cfg = GoalVLMConfig()
    cfg.detector.backend = "yolo"  # type: ignore[assignment]  # assignment is not validated: the app still checks
    with pytest.raises(UnknownBackend, match="unknown detector backend 'yolo'"):
        detector_app_factory()(cfg)
    with pytest.raises(UnknownBackend, match="call itself"):
        detector_app_factory()(GoalVLMConfig.load(detector={"backend": "http"}))


# --- the real process -------------------------------------------------------------------------------------------


def _serve_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "goalvlm.cli", "serve", "detector", *args]


def test_goalvlm_serve_rejects_an_unknown_backend(tmp_path):
    env = {**os.environ, "GOALVLM_DETECTOR__BACKEND": "yolo"}
    proc = subprocess.run(_serve_cmd("--port", str(free_port())), env=env, capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 2 and "bad config" in proc.stderr and "detector.backend" in proc.stderr, proc.stderr
    assert "input_value='yolo'" in proc.stderr


def test_goalvlm_serve_runs_from_config_and_environment_and_stops_cleanly(tmp_path):
    config = tmp_path / "station.yaml"
    config.write_text("detector:\n  backend: sim\n  max_body_mb: 8\n")
    port = free_port()
    env = {**os.environ, "GOALVLM_DETECTOR__MAX_BODY_MB": "0.01"}  # the environment overrides the file
    proc = subprocess.Popen(_serve_cmd("--port", str(port), "--config", str(config)), env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        url = f"http://127.0.0.1:{port}"
        wait_ready(url, timeout_s=60)
        assert httpx.get(url + "/health").json()["service"] == "detector"
        assert _post(url, {"image": "A" * 20000, "prompts": ["x"]}).status_code == 413
    finally:
        proc.send_signal(signal.SIGTERM)
        _, stderr = proc.communicate(timeout=20)
    # uvicorn finishes its graceful shutdown, then re-raises the signal (exit status -SIGTERM, as is usual)
    assert proc.returncode in (0, -signal.SIGTERM)
    lines = [json.loads(line) for line in stderr.splitlines() if line.startswith("{")]
    assert any(e.get("msg", "").startswith("Finished server process") for e in lines), stderr[-2000:]
    assert any(e.get("path") == "/v1/detect" and e.get("status") == 413 for e in lines), stderr[-2000:]


# --- the sam3 backend behind the server (a tiny random Sam3Model saved to disk, loaded by the registry) ---------


def test_sam3_backend_served_end_to_end_with_concurrent_clients(tmp_path):
    from test_sam3_backend import build_tiny_sam3_checkpoint

    checkpoint = build_tiny_sam3_checkpoint(tmp_path / "tiny-sam3")
    cfg = GoalVLMConfig.load(detector={"backend": "sam3", "checkpoint": str(checkpoint), "device": "cpu",
                                       "batch_window_ms": 20.0, "max_batch": 4})
    app = detector_app_factory()(cfg)
    rng = np.random.default_rng(5)
    frames = [rng.integers(0, 256, (48, 64, 3), dtype=np.uint8) for _ in range(4)]
    with BackgroundServer(app) as url:
        wait_ready(url, timeout_s=120)
        assert httpx.get(url + "/ready").json()["backend"] == "sam3"
        backend = app.state.holder.get()
        expected = [backend.detect(f, ["chair", "red sofa"], 0.0) for f in frames]
        answers: dict[int, list] = {}

        def call(i: int) -> None:
            with DetectorClient(url, timeout_s=60, image_format="png") as client:
                answers[i] = client.detect(frames[i], ["chair", "red sofa"], 0.0)

        threads = [threading.Thread(target=call, args=(i,)) for i in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    for i in range(4):
        got, want = answers[i], expected[i]
        assert got and [(d.prompt, d.box) for d in got] == [(d.prompt, d.box) for d in want]
        np.testing.assert_allclose([d.score for d in got], [d.score for d in want], rtol=1e-4, atol=1e-6)
        for a, b in zip(got, want, strict=True):
            assert a.mask.shape == (48, 64)
            np.testing.assert_array_equal(a.mask, b.mask)
