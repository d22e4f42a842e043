"""Chat models for the acquisition agent: an OpenAI-compatible HTTP client behind a protocol.

``OpenAIChat`` is the real ``openai`` client, so it talks to OpenAI, vLLM,
Ollama, llama.cpp or any server with ``/v1/chat/completions``. The key is
read from an environment variable named in the config and never stored,
logged or put in an error message (:func:`redact` scrubs it from any text
that leaves this module).

What is asked of the model lives with the stage that asks: the accept/reject
decision in :mod:`skytrace.acquisition.decide`, query proposals in
:mod:`skytrace.acquisition.queries`.
"""

from __future__ import annotations

import json
import logging
import os
import re
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol, TypeVar, cast

from skytrace.types import SkytraceError

if TYPE_CHECKING:
    from openai.types.chat import ChatCompletionMessageParam
    from pydantic import BaseModel

log = logging.getLogger(__name__)

T = TypeVar("T", bound="BaseModel")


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

    def complete(self, messages: list[dict[str, Any]]) -> str:
        try:
            reply = self._client.chat.completions.create(
                model=self.config.model,
                messages=cast("list[ChatCompletionMessageParam]", messages),
                temperature=self.config.temperature,
                response_format={"type": "json_object"},
            )
        except self._openai.APIStatusError as exc:
            raise ChatError(
                redact(f"HTTP {exc.status_code}: {first_line(exc.message)}", self._secret)
            ) from None
        except self._openai.APITimeoutError:
            raise ChatError(f"no answer within {self.config.timeout_s:g} s") from None
        except self._openai.APIError as exc:
            raise ChatError(redact(first_line(str(exc)), self._secret)) from None
        content = reply.choices[0].message.content if reply.choices else None
        if not content:
            raise ChatError("empty answer")
        return content


def first_line(text: str) -> str:
    return (text or "").strip().splitlines()[0][:300] if (text or "").strip() else "error"


def validate_answer(schema: type[T], obj: dict[str, Any]) -> T:
    """``obj`` as the pydantic model ``schema``, or a one-line ValueError saying how it is off."""
    from pydantic import ValidationError

    try:
        return schema.model_validate(obj)
    except ValidationError as exc:
        raise ValueError(
            f"answer does not match the schema ({exc.error_count()} error(s))"
        ) from None


def parse_json_object(text: str) -> dict[str, Any]:
    """The JSON object in a reply, tolerating a ```json fence around it."""
    fenced = re.search(r"```(?:json)?\s*(\{.*\})\s*```", text, re.DOTALL)
    body = fenced.group(1) if fenced else text.strip()
    obj = json.loads(body)
    if not isinstance(obj, dict):
        raise ValueError("not a JSON object")
    return obj
