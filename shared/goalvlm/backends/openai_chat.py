"""The ``openai`` reasoner backend: the prompt chain over any OpenAI-compatible chat-completions endpoint
(vLLM or Ollama serving SpaceOM or another VLM).

Images go as ``data:`` URLs inside the user message. Replies are parsed and validated by
``prompt_chain`` (pydantic); a malformed reply is retried once with the parser's complaint appended, and
if it is still unusable the answer is ``degraded=True`` with the reason (uniform frontier scores).
Transport failures (connection refused, timeouts, HTTP errors) raise ``BackendUnavailable``.
"""

from __future__ import annotations

from typing import Any

import httpx

from goalvlm.backends import prompt_chain
from goalvlm.backends.prompt_chain import PromptTemplates
from goalvlm.perception import BackendUnavailable, ReasonRequest, ReasonResult


class OpenAIReasoner:
    name = "openai"

    def __init__(
        self,
        base_url: str = "http://127.0.0.1:8000/v1",
        model: str = "SpaceOM",
        timeout_s: float = 5.0,
        api_key: str | None = None,
        mode: str = "all",
        templates: PromptTemplates | None = None,
        max_frontiers: int = 4,
        temperature: float = 0.0,
        max_tokens: int = 512,
        json_mode: bool = True,
        malformed_retries: int = 1,
        transport: httpx.BaseTransport | None = None,
    ) -> None:
        if mode not in ("all", "chain"):
            raise ValueError(f"mode must be 'all' or 'chain', got {mode!r}")
        self.model = model
        self.mode = mode
        self.templates = templates or prompt_chain.load_templates()
        self.max_frontiers = max_frontiers
        self.temperature = temperature
        self.max_tokens = max_tokens
        self.json_mode = json_mode
        self.malformed_retries = malformed_retries
        headers = {"authorization": f"Bearer {api_key}"} if api_key else {}
        self._http = httpx.Client(base_url=base_url.rstrip("/") + "/", timeout=timeout_s, headers=headers,
                                  transport=transport, trust_env=False)
        self.calls = 0

    def close(self) -> None:
        self._http.close()

    def complete(self, messages: list[dict[str, Any]]) -> str:
        """One chat-completions call; the reply text ("" when the endpoint sent no text)."""
        payload: dict[str, Any] = {"model": self.model, "messages": messages, "temperature": self.temperature,
                                   "max_tokens": self.max_tokens}
        if self.json_mode:
            payload["response_format"] = {"type": "json_object"}
        self.calls += 1
        try:
            resp = self._http.post("chat/completions", json=payload)
        except httpx.HTTPError as exc:
            raise BackendUnavailable(f"chat endpoint {self._http.base_url}: {type(exc).__name__}: {exc}") from None
        if resp.status_code != 200:
            raise BackendUnavailable(f"chat endpoint answered HTTP {resp.status_code}: {resp.text[:300]}")
        try:
            content = resp.json()["choices"][0]["message"].get("content")
        except (ValueError, KeyError, IndexError, TypeError, AttributeError):
            return ""  # treated as a malformed reply: retried, then degraded
        if isinstance(content, list):  # some servers return content parts
            content = "".join(p.get("text", "") for p in content if isinstance(p, dict))
        return content if isinstance(content, str) else ""

    def reason(self, request: ReasonRequest) -> ReasonResult:
        if not request.goal.strip():
            raise ValueError("the goal text is empty")
        return prompt_chain.run_chain(
            request,
            self.complete,
            mode=self.mode,
            backend=self.name,
            image="data_url",
            templates=self.templates,
            max_frontiers=self.max_frontiers,
            retries=self.malformed_retries,
        )
