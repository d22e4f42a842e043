"""Accept or reject a scored video, from its metadata and aggregated scores (paper III-A).

The rule policy (:func:`rule_decision`) is the offline default: accept when at least one
static-view segment qualifies. With a chat model, the model decides from the same summary
(:func:`decide_with_chat`): it must answer JSON ``{"decision": "accept"|"reject", "reason":
str}``, validated with pydantic; a malformed answer is asked again, and after ``attempts``
failures (or an HTTP error the client's own retries did not clear) the rules decide and the
decision is marked ``fallback``. Either way a video is accepted only with a qualifying
segment to cut (:func:`decide`).
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from typing import Any, Literal

from skytrace.acquisition.aggregate import FilterConfig, VideoSummary
from skytrace.acquisition.catalog import VideoRow
from skytrace.models.chat import (
    ChatError,
    ChatModel,
    first_line,
    parse_json_object,
    validate_answer,
)

log = logging.getLogger(__name__)


def rule_decision(summary: VideoSummary, cfg: FilterConfig = FilterConfig()) -> tuple[str, str]:
    """The offline policy: accept when at least one segment qualifies. Returns (decision, reason)."""
    good = summary.qualifying
    if good:
        secs = sum(s.duration_s for s in good)
        return "accept", (
            f"{len(good)} static-view segment(s), {secs:.1f} s, relevance "
            f"{min(s.relevance for s in good):.2f}+, static {min(s.static_confidence for s in good):.2f}+"
        )
    if summary.samples == 0:
        return "reject", "no frame could be sampled"
    if summary.kept == 0:
        return "reject", "no frame shows a drone with confidence (margin ≥ τ)"
    if not summary.segments:
        return "reject", (
            f"camera not static where the drone is seen (static in "
            f"{summary.static_fraction:.0%} of samples)"
        )
    best = max(summary.segments, key=lambda s: s.duration_s)
    return "reject", f"no qualifying segment; longest: {best.duration_s:.1f} s, {best.why_not}"


def decision_inputs(video: VideoRow, summary: dict[str, Any]) -> dict[str, Any]:
    """What the decider sees: metadata and aggregated scores (no paths, no secrets)."""
    meta = {
        k: getattr(video, k)
        for k in (
            "source",
            "platform",
            "title",
            "uploader",
            "upload_date",
            "license",
            "duration_s",
            "width",
            "height",
            "fps",
            "query",
        )
    }
    return {"metadata": {k: v for k, v in meta.items() if v is not None}, "scores": summary}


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
    from pydantic import BaseModel, ConfigDict

    class Answer(BaseModel):
        model_config = ConfigDict(extra="ignore")
        decision: Literal["accept", "reject"]
        reason: str

    a = validate_answer(Answer, obj)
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
            errors.append(f"malformed answer: {first_line(str(exc))}")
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


@dataclass(frozen=True)
class Decision:
    """What :func:`decide` concluded, and who concluded it."""

    decision: Literal["accept", "reject"]
    reason: str
    decider: str  # "rules" or the chat model's name
    fallback: bool  # the chat model failed and the rules decided
    inputs: dict[str, Any]  # what the decider saw


def decide(
    video: VideoRow,
    summary: VideoSummary,
    cfg: FilterConfig,
    chat: ChatModel | None = None,
    attempts: int = 3,
) -> Decision:
    """The rules' decision, or the chat model's when one is given; never accept without a segment."""
    inputs = decision_inputs(video, summary.to_dict())
    rules = rule_decision(summary, cfg)
    decision, reason = rules
    decider, fallback = "rules", False
    if chat is not None:
        answer = decide_with_chat(chat, inputs, attempts, rules)
        decision, reason, fallback = answer.decision, answer.reason, answer.fallback
        decider = "rules" if fallback else chat.name
    if decision == "accept" and not summary.qualifying:
        decision = "reject"
        reason = f"{reason} — but no static-view segment meets the thresholds ({rules[1]})"
    return Decision(
        "accept" if decision == "accept" else "reject", reason, decider, fallback, inputs
    )
