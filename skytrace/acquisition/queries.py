"""Search queries for a topic: proposed by a chat model, or expanded from templates offline.

The agent loop (in ``skytrace.run.acquire``) asks for a few new queries per
round, searches, filters, and stops when enough accepted seconds are in the
catalog or no new query comes.
"""

from __future__ import annotations

import itertools
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

from skytrace.models.chat import ChatError, ChatModel, parse_json_object

log = logging.getLogger(__name__)


class QueryProposer(Protocol):
    @property
    def name(self) -> str: ...

    def propose(self, topic: str, platform: str, n: int, exclude: Sequence[str]) -> list[str]: ...


# Ground-to-sky footage, said the way uploaders say it, in the languages of the big platforms.
_TEMPLATES: dict[str, tuple[str, ...]] = {
    "en": (
        "{topic}",
        "{topic} flying in the sky filmed from the ground",
        "{topic} hovering tripod shot",
        "{topic} flyby ground view",
        "{topic} test flight static camera",
        "{topic} in the distance sky",
    ),
    "zh": ("{topic} 地面拍摄 飞行", "{topic} 悬停 天空", "{topic} 试飞 固定机位"),
    "ja": ("{topic} 飛行 地上から撮影", "{topic} ホバリング 空"),
    "es": ("{topic} volando en el cielo desde el suelo", "{topic} vuelo de prueba cámara fija"),
    "ru": ("{topic} полет в небе съемка с земли",),
    "de": ("{topic} Flug am Himmel vom Boden gefilmt",),
}

# Drone words per language, so "drone" becomes 无人机 in Chinese queries and so on.
_DRONE_WORD = {
    "en": "drone",
    "zh": "无人机",
    "ja": "ドローン",
    "es": "dron",
    "ru": "дрон",
    "de": "Drohne",
}


@dataclass(frozen=True)
class TemplateQueries:
    """Offline proposer: topic × phrasing × language, in a fixed, interleaved order."""

    languages: tuple[str, ...] = ("en", "zh", "ja", "es", "ru", "de")
    name: str = "templates"

    def propose(self, topic: str, platform: str, n: int, exclude: Sequence[str]) -> list[str]:
        seen = {q.casefold() for q in exclude}
        per_lang = []
        for lang in self.languages:
            t = topic if lang == "en" else topic.replace("drone", _DRONE_WORD[lang])
            if lang != "en" and t == topic and "drone" not in topic:
                t = f"{topic} {_DRONE_WORD[lang]}"
            per_lang.append([tpl.format(topic=t) for tpl in _TEMPLATES[lang]])
        if platform == "bilibili":  # Chinese first where the audience is
            per_lang.sort(
                key=lambda qs: 0 if any("\u4e00" <= ch <= "\u9fff" for ch in qs[0]) else 1
            )
        out: list[str] = []
        for q in itertools.chain.from_iterable(itertools.zip_longest(*per_lang)):
            if q and q.casefold() not in seen:
                seen.add(q.casefold())
                out.append(q)
            if len(out) == n:
                break
        return out


QUERY_SYSTEM = (
    "You help collect videos of drones filmed from the ground by a static camera (tripod), "
    "for a 3D trajectory dataset. Propose diverse search queries for the given platform: vary drone "
    "models, scenes (city, field, mountains, night), and languages (English, Chinese, Japanese, Spanish, "
    "Russian, …) as that platform's uploaders would write them. Avoid queries that find onboard/FPV "
    "footage, reviews or tutorials. Do not repeat the queries already used. "
    'Answer with JSON only: {"queries": ["...", "..."]}.'
)


@dataclass
class ChatQueries:
    """Queries proposed by a chat model; falls back to templates when it fails."""

    chat: ChatModel
    fallback: TemplateQueries = TemplateQueries()

    @property
    def name(self) -> str:
        return self.chat.name

    def propose(self, topic: str, platform: str, n: int, exclude: Sequence[str]) -> list[str]:
        import json

        messages = [
            {"role": "system", "content": QUERY_SYSTEM},
            {
                "role": "user",
                "content": json.dumps(
                    {
                        "topic": topic,
                        "platform": platform,
                        "n": n,
                        "already_used": list(exclude)[-50:],
                    }
                ),
            },
        ]
        try:
            obj = parse_json_object(self.chat.complete(messages))
            queries = [str(q).strip() for q in obj.get("queries", []) if str(q).strip()]
        except (ChatError, ValueError) as exc:
            log.warning("%s could not propose queries (%s); using templates", self.chat.name, exc)
            return self.fallback.propose(topic, platform, n, exclude)
        seen = {q.casefold() for q in exclude}
        out = []
        for q in queries:
            if q.casefold() not in seen:
                seen.add(q.casefold())
                out.append(q)
        return out[:n]
