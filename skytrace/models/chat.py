"""Chat models for the acquisition agent: OpenAI-compatible HTTP, and the offline rule policy.

``OpenAIChat`` is the real ``openai`` client, so it talks to OpenAI, vLLM,
Ollama, llama.cpp or any server with ``/v1/chat/completions``. The key is
read from an environment variable named in the config and never stored,
logged or put in an error message (:func:`redact` scrubs it from any text
that leaves this module).

The decider asks for JSON ``{"decision": "accept"|"reject", "reason": str}``,
validated with pydantic; a malformed answer is asked again, and after
``attempts`` failures (or an HTTP error the client's own retries did not
clear) the rules decide and the decision is marked ``fallback``.
"""

from __future__ import annotations

import json
import logging
import os
import re
from dataclasses import dataclass
from typing import Any, Literal, Protocol

from skytrace.types import SkytraceError

log = logging.getLogger(__name__)


class ChatError(Exception):
    """The chat model did not give a usable answer (message already redacted)."""


class ChatModel(Protocol):
    name: str

    def complete(self, messages: list[dict[str, str]]) -> str:
        """The assistant's reply text. Raises ChatError."""
        ...


@dataclass(frozen=True, kw_only=True)
class ChatConfig:
    model: str = "gpt-4o"
    base_url: str | None = None  # None: OpenAI; e.g. http://localhost:11434/v1 for Ollama
    api_key_env: str = (
        "OPENAI_API_KEY"  # the variable holding the key (the key itself is never stored)
    )
    timeout_s: float = 60.0
    max_retries: int = 2  # the client's own retries (429, 5xx, timeouts), with backoff
    attempts: int = 3  # asks per decision before the rules decide
    temperature: float = 0.0


_LOCAL = re.compile(r"^https?://(localhost|127\.0\.0\.1|\[::1\])(:\d+)?(/|$)")


def redact(text: str, secret: str | None) -> str:
    if secret:
        text = text.replace(secret, "***")
    return re.sub(r"\bsk-[A-Za-z0-9_\-]{8,}", "sk-***", text)


class OpenAIChat:
    """Chat completions through the ``openai`` client (holds the client: real state)."""

    def __init__(self, config: ChatConfig) -> None:
        try:
            import openai
        except ImportError:
            raise SkytraceError(
                "the chat model needs the openai package: pip install openai"
            ) from None
        key = os.environ.get(config.api_key_env)
        if not key:
            if config.base_url and _LOCAL.match(config.base_url):
                key = "not-needed"  # local servers (Ollama, llama.cpp) take any key
            else:
                raise SkytraceError(
                    f"chat model {config.model!r} needs an API key in ${config.api_key_env}, "
                    "which is not set (or pass --chat-key-env NAME)"
                )
        self.config = config
        self.name = f"chat:{config.model}"
        self._secret = key
        self._openai = openai
        self._client = openai.OpenAI(
            api_key=key,
            base_url=config.base_url,
            timeout=config.timeout_s,
            max_retries=config.max_retries,
        )

    def complete(self, messages: list[dict[str, str]]) -> str:
        try:
            reply = self._client.chat.completions.create(
                model=self.config.model,
                messages=messages,  # type: ignore[arg-type]
                temperature=self.config.temperature,
                response_format={"type": "json_object"},
            )
        except self._openai.APIStatusError as exc:
            raise ChatError(
                redact(f"HTTP {exc.status_code}: {_first_line(exc.message)}", self._secret)
            ) from None
        except self._openai.APITimeoutError:
            raise ChatError(f"no answer within {self.config.timeout_s:g} s") from None
        except self._openai.APIError as exc:
            raise ChatError(redact(_first_line(str(exc)), self._secret)) from None
        content = reply.choices[0].message.content if reply.choices else None
        if not content:
            raise ChatError("empty answer")
        return content


def _first_line(text: str) -> str:
    return (text or "").strip().splitlines()[0][:300] if (text or "").strip() else "error"


def parse_json_object(text: str) -> dict[str, Any]:
    """The JSON object in a reply, tolerating a ```json fence around it."""
    fenced = re.search(r"```(?:json)?\s*(\{.*\})\s*```", text, re.DOTALL)
    body = fenced.group(1) if fenced else text.strip()
    obj = json.loads(body)
    if not isinstance(obj, dict):
        raise ValueError("not a JSON object")
    return obj


# -- decisions ------------------------------------------------------------------------------

DECIDE_SYSTEM = (
    "You curate videos for a dataset of drones filmed from the ground by a static camera. "
    "Accept a video only if a drone is visible and the camera is static (tripod or still hand), "
    "so the drone's motion is seen against a stable background; reject first-person/onboard footage, "
    "panning or shaking cameras, tutorials, unboxings and videos without a visible drone. "
    "You get the video's metadata and scores a vision-language model computed on frames sampled at 2 Hz: "
    "relevance (share of the best 'drone visible' prompt, 0-1), static_confidence "
    "(p(static) - p(dynamic), -1..1) and candidate static-view segments. The paper's thresholds are "
    "relevance >= 0.7 and static_confidence >= 0.3. "
    'Answer with one JSON object only: {"decision": "accept" or "reject", "reason": "<one sentence>"}.'
)


def decision_messages(summary: dict[str, Any]) -> list[dict[str, str]]:
    return [
        {"role": "system", "content": DECIDE_SYSTEM},
        {"role": "user", "content": json.dumps(summary, sort_keys=True)},
    ]


def _validate_decision(obj: dict[str, Any]) -> tuple[str, str]:
    from pydantic import BaseModel, ConfigDict, ValidationError

    class Answer(BaseModel):
        model_config = ConfigDict(extra="ignore")
        decision: Literal["accept", "reject"]
        reason: str

    try:
        a = Answer.model_validate(obj)
    except ValidationError as exc:
        raise ValueError(
            f"answer does not match the schema ({exc.error_count()} error(s))"
        ) from None
    return a.decision, a.reason.strip()[:500] or "(no reason given)"


@dataclass(frozen=True)
class ChatDecision:
    decision: str
    reason: str
    fallback: bool  # True: the chat model failed and these are the rules' decision and reason
    attempts: int
    errors: tuple[str, ...]


def decide_with_chat(
    chat: ChatModel, summary: dict[str, Any], attempts: int, rules: tuple[str, str]
) -> ChatDecision:
    """Ask ``chat``; validate; retry malformed answers; fall back to ``rules`` (decision, reason)."""
    errors: list[str] = []
    messages = decision_messages(summary)
    for attempt in range(1, attempts + 1):
        try:
            text = chat.complete(messages)
        except ChatError as exc:
            errors.append(str(exc))
            log.info("%s: %s", chat.name, exc)
            continue
        try:
            decision, reason = _validate_decision(parse_json_object(text))
        except ValueError as exc:  # json.JSONDecodeError is a ValueError
            errors.append(f"malformed answer: {_first_line(str(exc))}")
            messages = [
                *decision_messages(summary),
                {"role": "assistant", "content": text[:2000]},
                {
                    "role": "user",
                    "content": "That was not valid. Reply with JSON only: "
                    '{"decision": "accept" or "reject", "reason": "..."}',
                },
            ]
            continue
        return ChatDecision(decision, reason, False, attempt, tuple(errors))
    decision, reason = rules
    return ChatDecision(
        decision,
        f"{reason} [rules; chat model failed: {errors[-1] if errors else '?'}]",
        True,
        attempts,
        tuple(errors),
    )
