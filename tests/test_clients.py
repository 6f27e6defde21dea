"""HTTP clients: retry with backoff, timeouts, and the circuit breaker (fail fast while a server is down,
recover when it returns), against real uvicorn servers and ports where nothing listens."""

from __future__ import annotations

import threading
import time

import httpx
import pytest
from _serving import BackgroundServer, detector_app_factory, free_port, reasoner_app_factory, scene
from goalvlm.backends import make_detector, make_reasoner
from goalvlm.backends.prior import PriorReasoner
from goalvlm.clients import BadRequest, CircuitBreaker, DetectorClient, ReasonerClient
from goalvlm.config import DetectorConfig, GoalVLMConfig, ReasonerConfig
from goalvlm.perception import BackendUnavailable, Detector, FrontierQuery, Reasoner, ReasonRequest


class FakeClock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_breaker_opens_after_k_failures_and_half_opens_after_the_cool_down():
    clock = FakeClock()
    breaker = CircuitBreaker(failure_threshold=3, reset_timeout_s=5.0, clock=clock)
    for _ in range(2):
        assert breaker.before_call() is False
        breaker.record_failure("refused")
    assert breaker.state == "closed"
    breaker.before_call()
    breaker.record_failure("refused")
    assert breaker.state == "open"
    with pytest.raises(BackendUnavailable, match="circuit open after 3 failures.*refused"):
        breaker.before_call()
    clock.now += 5.0
    assert breaker.state == "half_open"
    assert breaker.before_call() is True  # the one trial call
    with pytest.raises(BackendUnavailable):  # a second caller while the trial is out
        breaker.before_call()
    breaker.record_failure("still refused")
    assert breaker.state == "open"  # one failed trial re-opens at once
    clock.now += 5.0
    assert breaker.before_call() is True
    breaker.record_success()
    assert breaker.state == "closed" and breaker.before_call() is False


def test_a_success_resets_the_failure_count():
    breaker = CircuitBreaker(failure_threshold=2, clock=FakeClock())
    breaker.record_failure("x")
    breaker.record_success()
    breaker.record_failure("x")
    assert breaker.state == "closed"


def _request(n: int = 2) -> ReasonRequest:
    return ReasonRequest(goal="sink", frontiers=[FrontierQuery(i, 1.0 + i, 0.0) for i in range(n)])


@pytest.fixture(scope="module")
def prior() -> PriorReasoner:
    return PriorReasoner()


def test_circuit_opens_when_the_server_is_down_fails_fast_and_recovers(prior):
    port = free_port()  # nothing listens here yet
    client = ReasonerClient(f"http://127.0.0.1:{port}", timeout_s=1.0, retries=1, backoff_s=0.01,
                            failure_threshold=2, reset_timeout_s=1.0)
    for _ in range(2):
        with pytest.raises(BackendUnavailable, match="ConnectError"):
            client.reason(_request())
    assert client.breaker.state == "open"

    app = reasoner_app_factory()(GoalVLMConfig(), reasoner=prior)
    with BackgroundServer(app, port=port) as url:
        # the server is back, but the circuit is still open: the call fails at once without any request
        t0 = time.perf_counter()
        with pytest.raises(BackendUnavailable, match="circuit open"):
            client.reason(_request())
        assert time.perf_counter() - t0 < 0.5
        assert "/v1/reason" not in _metrics(url)
        time.sleep(1.05)
        result = client.reason(_request())  # half-open trial succeeds
        assert client.breaker.state == "closed" and result.backend == "prior"
        assert set(result.frontier_scores) == {0, 1}
    client.close()


def _metrics(url: str) -> str:
    return httpx.get(url + "/metrics").text


def test_a_failed_trial_reopens_without_retrying():
    port = free_port()
    client = DetectorClient(f"http://127.0.0.1:{port}", retries=3, backoff_s=0.2, failure_threshold=1,
                            reset_timeout_s=0.2)
    rgb, gt = scene()
    with pytest.raises(BackendUnavailable):
        client.detect(rgb, ["chair"], 0.3, gt)
    time.sleep(0.25)
    t0 = time.perf_counter()
    with pytest.raises(BackendUnavailable, match="ConnectError"):
        client.detect(rgb, ["chair"], 0.3, gt)  # the trial: one attempt, no 0.2 s + 0.4 s + 0.8 s backoff
    assert time.perf_counter() - t0 < 0.5
    assert client.breaker.state == "open"


class FlakyReasoner:
    """The prior behind a model host that is overloaded for its first ``failures`` calls."""

    name = "prior"

    def __init__(self, inner: Reasoner, failures: int) -> None:
        self.inner = inner
        self.failures = failures
        self.calls = 0

    def reason(self, request):
        self.calls += 1
        if self.calls <= self.failures:
            raise BackendUnavailable("model host overloaded")
        return self.inner.reason(request)


def test_retries_with_backoff_ride_out_transient_503s(prior):
    backend = FlakyReasoner(prior, failures=2)
    app = reasoner_app_factory()(GoalVLMConfig(), reasoner=backend)
    with BackgroundServer(app) as url, ReasonerClient(url, retries=2, backoff_s=0.01) as client:
        result = client.reason(_request())
        assert backend.calls == 3 and client.breaker.state == "closed"
        assert sum(result.frontier_scores.values()) == pytest.approx(1.0)
        backend.calls, backend.failures = 0, 10
        with pytest.raises(BackendUnavailable, match="503.*overloaded"):
            client.reason(_request())
        assert backend.calls == 3


class SlowReasoner:
    name = "prior"

    def __init__(self, inner: Reasoner, delay_s: float) -> None:
        self.inner, self.delay_s = inner, delay_s

    def reason(self, request):
        time.sleep(self.delay_s)
        return self.inner.reason(request)


def test_a_slow_server_times_out(prior):
    app = reasoner_app_factory()(GoalVLMConfig(), reasoner=SlowReasoner(prior, 1.0))
    with BackgroundServer(app) as url, ReasonerClient(url, timeout_s=0.2, retries=0) as client:
        t0 = time.perf_counter()
        with pytest.raises(BackendUnavailable, match="Timeout"):
            client.reason(_request())
        assert time.perf_counter() - t0 < 0.9


def test_bad_requests_raise_bad_request_and_do_not_trip_the_breaker(prior):
    app = reasoner_app_factory()(GoalVLMConfig(), reasoner=prior)
    with BackgroundServer(app) as url, ReasonerClient(url, failure_threshold=1) as client:
        for _ in range(3):
            with pytest.raises(BadRequest, match="422.*at most 4") as info:
                client.reason(_request(n=5))
            assert info.value.status == 422
        assert client.breaker.state == "closed"


def test_clients_implement_the_library_interfaces_and_the_registry_builds_them():
    det = make_detector(DetectorConfig(backend="http", url="http://127.0.0.1:1", timeout_s=0.3))
    rea = make_reasoner(ReasonerConfig(backend="http", url="http://127.0.0.1:1", timeout_s=0.3))
    assert isinstance(det, DetectorClient) and isinstance(det, Detector)
    assert isinstance(rea, ReasonerClient) and isinstance(rea, Reasoner)
    assert not det.health() and not rea.ready()


def test_detector_client_against_a_real_server_under_concurrency():
    app = detector_app_factory()(GoalVLMConfig(), detector=make_detector(DetectorConfig(backend="sim")))
    rgb, gt = scene()
    with BackgroundServer(app) as url, DetectorClient(url, timeout_s=10) as client:
        assert client.health() and client.ready()
        results: list[int] = []

        def call() -> None:
            results.append(len(client.detect(rgb, ["fridge", "sofa"], 0.3, gt)))

        threads = [threading.Thread(target=call) for _ in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert len(results) == 4 and len(set(results)) == 1 and results[0] >= 1
