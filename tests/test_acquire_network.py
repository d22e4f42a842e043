"""Acquisition over real HTTP on 127.0.0.1: yt-dlp downloads, and the openai client against a scripted server."""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest
from servers import ChatScript, Reply, chat_server, serve, video_host

from skytrace.acquisition.aggregate import FilterConfig
from skytrace.acquisition.catalog import Catalog
from skytrace.acquisition.decide import decide_with_chat
from skytrace.acquisition.queries import ChatQueries
from skytrace.acquisition.sources import Candidate, DownloadPolicy, FolderSource, UrlListSource
from skytrace.models.chat import ChatConfig, OpenAIChat
from skytrace.run.acquire import AcquireConfig, acquire

FAST = DownloadPolicy(retries=1, backoff_s=0.01, sleep_between_s=0.0, socket_timeout_s=5.0)
SECRET = "sk-test-SECRET0123456789abcdef"


def test_ytdlp_downloads_from_loopback_and_failures_become_rows(acquisition_folder, tmp_path):
    files = {
        "good.mp4": acquisition_folder / "good_a.mp4",
        "pan.mp4": acquisition_folder / "pan.mp4",
        "junk.mp4": acquisition_folder / "broken.mp4",
    }
    with serve(video_host(files)) as base:
        urls = tmp_path / "urls.txt"
        urls.write_text(
            "\n".join(
                [
                    "# drones to fetch",
                    f"{base}/videos/good.mp4",
                    f"{base}/videos/pan.mp4  # a panning camera",
                    f"{base}/cut/good.mp4",
                    f"{base}/videos/missing.mp4",
                    "http://127.0.0.1:9/unreachable.mp4",
                    f"{base}/videos/junk.mp4",
                    f"{base}/videos/good.mp4",  # listed twice: one row
                ]
            )
            + "\n"
        )
        ds = tmp_path / "ds"
        report = acquire(ds, [UrlListSource(urls, FAST)], AcquireConfig(policy=FAST))
    assert report.new_videos == 6
    with Catalog(ds / "catalog.sqlite") as cat:
        by_url = {
            v.url.rsplit("/", 2)[-2] + "/" + v.url.rsplit("/", 1)[-1]: v for v in cat.videos()
        }
        good = by_url["videos/good.mp4"]
        assert good.state == "accepted" and Path(good.path).name == f"v{good.id:06d}.mp4"
        assert Path(good.path).read_bytes() == files["good.mp4"].read_bytes()
        assert good.platform == "generic" and good.content_hash
        assert by_url["videos/pan.mp4"].state == "rejected"
        for key, needle in (
            ("cut/good.mp4", ""),
            ("videos/missing.mp4", "404"),
            ("127.0.0.1:9/unreachable.mp4", ""),
            ("videos/junk.mp4", ""),
        ):
            row = next(
                v
                for k, v in by_url.items()
                if k.endswith(key.split("/", 1)[-1]) and key.split("/")[0] in v.url
            )
            assert row.state == "failed" and row.reason and "\n" not in row.reason, (key, row)
            assert needle in row.reason
        assert len(cat.clips(good.id)) >= 1
    leftovers = [p for p in (ds / "videos").iterdir() if not p.name.startswith("v0")]
    assert not leftovers and not any((ds / ".tmp").iterdir())


def _chat(base: str, **kw: object) -> OpenAIChat:
    os.environ["SKYTRACE_TEST_KEY"] = SECRET
    cfg = {
        "model": "test-model",
        "base_url": f"{base}/v1",
        "api_key_env": "SKYTRACE_TEST_KEY",
        "timeout_s": 5.0,
        "max_retries": 2,
    } | kw
    return OpenAIChat(ChatConfig(**cfg))  # type: ignore[arg-type]


SUMMARY = {"metadata": {"title": "x"}, "scores": {"relevance": 0.9}}
RULES = ("reject", "rules say no")
GOOD = '{"decision": "accept", "reason": "a drone hovers against a still sky"}'


@pytest.mark.parametrize(
    "replies, decision, fallback, requests",
    [
        ([Reply(content=GOOD)], "accept", False, 1),
        (
            [Reply(content="I would accept this one."), Reply(content=f"```json\n{GOOD}\n```")],
            "accept",
            False,
            2,
        ),
        (
            [Reply(content='{"decision": "maybe", "reason": 3}'), Reply(content=GOOD)],
            "accept",
            False,
            2,
        ),
        ([Reply(status=429), Reply(content=GOOD)], "accept", False, 2),  # the client's own retry
        (
            [Reply(status=500)],
            "reject",
            True,
            9,
        ),  # 3 attempts x (1 + 2 client retries), then the rules
        ([Reply(content="not json at all")], "reject", True, 3),
    ],
)
def test_chat_decisions_validate_retry_and_fall_back(replies, decision, fallback, requests):
    script = ChatScript(list(replies))
    with serve(chat_server(script)) as base:
        answer = decide_with_chat(_chat(base), SUMMARY, 3, RULES)
    assert (answer.decision, answer.fallback) == (decision, fallback)
    assert len(script.requests) == requests
    assert script.requests[0]["model"] == "test-model" and script.auth[0] == f"Bearer {SECRET}"
    if fallback:
        assert "rules say no" in answer.reason and "chat model failed" in answer.reason


def test_slow_chat_times_out_to_the_rules():
    script = ChatScript([Reply(content=GOOD, delay_s=2.0)])
    with serve(chat_server(script)) as base:
        answer = decide_with_chat(_chat(base, timeout_s=0.3, max_retries=0), SUMMARY, 2, RULES)
    assert answer.fallback and "no answer within 0.3 s" in answer.reason


def test_api_key_never_reaches_catalog_logs_or_errors(acquisition_folder, tmp_path):
    folder = tmp_path / "in"
    folder.mkdir()
    for name in ("good_a.mp4", "pan.mp4"):
        (folder / name).symlink_to(acquisition_folder / name)
    script = ChatScript([Reply(status=401, echo_auth=True)])  # a server that leaks the key back
    ds = tmp_path / "ds"
    with serve(chat_server(script)) as base:
        env = os.environ | {"SKYTRACE_TEST_KEY": SECRET}
        proc = subprocess.run(
            [
                sys.executable,
                "-m",
                "skytrace.cli",
                "acquire",
                "--folder",
                str(folder),
                "--out",
                str(ds),
                "--chat-model",
                "test-model",
                "--chat-base-url",
                f"{base}/v1",
                "--chat-key-env",
                "SKYTRACE_TEST_KEY",
                "-q",
            ],
            capture_output=True,
            text=True,
            env=env,
            timeout=300,
        )
        logged = subprocess.run(
            [
                sys.executable,
                "-c",
                "import logging, os, sys\n"
                "from skytrace.models.chat import *\n"
                "from skytrace.acquisition.decide import decide_with_chat\n"
                "logging.basicConfig(level=logging.DEBUG)\n"
                f"c = OpenAIChat(ChatConfig(model='m', base_url='{base}/v1', "
                "api_key_env='SKYTRACE_TEST_KEY', max_retries=0))\n"
                "print(decide_with_chat(c, {}, 1, ('reject', 'r')))",
            ],
            capture_output=True,
            text=True,
            env=env,
            timeout=120,
        )
    assert proc.returncode == 0, proc.stderr
    assert script.auth and all(a == f"Bearer {SECRET}" for a in script.auth)  # the key was sent...
    assert "401" in logged.stdout and "***" in logged.stdout
    for text in (proc.stdout, proc.stderr, logged.stdout, logged.stderr):
        assert SECRET not in text  # ...and never shown
    for f in ds.rglob("*"):
        if f.is_file():
            assert SECRET.encode() not in f.read_bytes(), f
    with Catalog(ds / "catalog.sqlite") as cat:
        decisions = cat.decisions()
        assert len(decisions) == 2 and all(d.fallback for d in decisions)
        assert all("HTTP 401" in d.reason for d in decisions)


def test_chat_model_decides_in_a_full_run(acquisition_folder, tmp_path):
    folder = tmp_path / "in"
    folder.mkdir()
    (folder / "good_a.mp4").symlink_to(acquisition_folder / "good_a.mp4")
    script = ChatScript([Reply(content=GOOD)])
    with serve(chat_server(script)) as base:
        os.environ["SKYTRACE_TEST_KEY"] = SECRET
        cfg = AcquireConfig(
            chat=ChatConfig(
                model="test-model", base_url=f"{base}/v1", api_key_env="SKYTRACE_TEST_KEY"
            )
        )
        acquire(tmp_path / "ds", [FolderSource(folder)], cfg)
    with Catalog(tmp_path / "ds" / "catalog.sqlite") as cat:
        (d,) = cat.decisions()
        assert d.decider == "chat:test-model" and not d.fallback and "hovers" in d.reason
        assert cat.clips(state="cut")
    sent = script.requests[0]["messages"][1]["content"]
    assert '"relevance"' in sent and '"segments"' in sent and str(folder) not in sent


@dataclass(frozen=True)
class _QueryFolder:
    """A search stand-in: each query 'finds' the clips whose name it contains."""

    folder: Path
    query: str
    name: str = "fake-search"

    def discover(self):  # type: ignore[no-untyped-def]
        for p in sorted(self.folder.glob("*.mp4")):
            yield Candidate(
                source=self.name, source_key=f"fake:{p.name}", path=str(p), query=self.query
            )

    def fetch(self, url_or_path, video_id, dest_dir, tmp_dir):  # type: ignore[no-untyped-def]
        return Path(url_or_path), {}


def test_query_agent_stops_at_the_target_and_records_queries(acquisition_folder, tmp_path):
    script = ChatScript(
        [
            Reply(content='{"queries": ["mavic 3 hovering", "无人机 悬停", "mavic 3 hovering"]}'),
            Reply(content=GOOD),
        ]
    )
    with serve(chat_server(script)) as base:
        proposer = ChatQueries(_chat(base))
        queries = proposer.propose("mavic 3", "youtube", 4, exclude=[])
    assert queries == ["mavic 3 hovering", "无人机 悬停"]

    good = tmp_path / "good"
    good.mkdir()
    (good / "good_a.mp4").symlink_to(acquisition_folder / "good_a.mp4")
    cfg = AcquireConfig(filter=FilterConfig(min_clip_s=3.0), target_seconds=1.0, max_rounds=3)
    report = acquire(
        tmp_path / "ds",
        [],
        cfg,
        topic="DJI Mavic 3 drone",
        platform="youtube",
        search=lambda q: _QueryFolder(good, q),
    )
    assert report.accepted_seconds >= 1.0
    with Catalog(tmp_path / "ds" / "catalog.sqlite") as cat:
        qs = cat.queries()
        # One round of template queries reached the target: no second round.
        assert len(qs) == cfg.queries_per_round and all(q.proposer == "templates" for q in qs)
        assert len(cat.videos()) == 1  # the same video found by every query is one row
