"""Real HTTP servers on 127.0.0.1 for the network tests: a video host and an OpenAI-compatible chat API."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path


@contextmanager
def serve(handler: type[BaseHTTPRequestHandler]) -> Iterator[str]:
    server = ThreadingHTTPServer(("127.0.0.1", 0), handler)
    server.daemon_threads = True
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}"
    finally:
        server.shutdown()
        server.server_close()


def video_host(files: dict[str, Path]) -> type[BaseHTTPRequestHandler]:
    """Serves ``files`` by name; ``/cut/<name>`` promises the whole file and hangs up halfway."""

    class Handler(BaseHTTPRequestHandler):
        def log_message(self, *args: object) -> None:
            pass

        def _send(self, head_only: bool) -> None:
            name = self.path.rsplit("/", 1)[-1]
            if name not in files:
                self.send_error(404, "not found")
                return
            data = files[name].read_bytes()
            self.send_response(200)
            self.send_header("Content-Type", "video/mp4")
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            if head_only:
                return
            if self.path.startswith("/cut/"):
                self.wfile.write(data[: len(data) // 2])
                self.wfile.flush()
                self.close_connection = True
                return
            self.wfile.write(data)

        def do_GET(self) -> None:  # noqa: N802 - http.server's naming
            self._send(False)

        def do_HEAD(self) -> None:  # noqa: N802
            self._send(True)

    return Handler


@dataclass
class Reply:
    status: int = 200
    content: str | None = None  # the assistant message; None with an error status
    delay_s: float = 0.0
    echo_auth: bool = (
        False  # put the request's Authorization header in the error body (a leaky server)
    )


@dataclass
class ChatScript:
    """Replies served in order (the last one repeats); records every request body and header."""

    replies: list[Reply]
    requests: list[dict] = field(default_factory=list)
    auth: list[str] = field(default_factory=list)

    def next(self) -> Reply:
        return self.replies.pop(0) if len(self.replies) > 1 else self.replies[0]


def chat_server(script: ChatScript) -> type[BaseHTTPRequestHandler]:
    lock = threading.Lock()

    class Handler(BaseHTTPRequestHandler):
        def log_message(self, *args: object) -> None:
            pass

        def do_POST(self) -> None:  # noqa: N802
            body = json.loads(self.rfile.read(int(self.headers.get("Content-Length", 0))) or b"{}")
            with lock:
                script.requests.append(body)
                script.auth.append(self.headers.get("Authorization", ""))
                reply = script.next()
            if reply.delay_s:
                time.sleep(reply.delay_s)
            if reply.status != 200:
                message = f"scripted {reply.status}"
                if reply.echo_auth:
                    message += f" for {self.headers.get('Authorization', '')}"
                payload = {"error": {"message": message, "type": "server_error"}}
            else:
                payload = {
                    "id": "chatcmpl-test",
                    "object": "chat.completion",
                    "created": int(time.time()),
                    "model": body.get("model", "test"),
                    "choices": [
                        {
                            "index": 0,
                            "finish_reason": "stop",
                            "message": {"role": "assistant", "content": reply.content},
                        }
                    ],
                    "usage": {"prompt_tokens": 1, "completion_tokens": 1, "total_tokens": 2},
                }
            data = json.dumps(payload).encode()
            try:
                self.send_response(reply.status)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                if reply.status == 429:
                    self.send_header("Retry-After", "0")
                self.end_headers()
                self.wfile.write(data)
            except (BrokenPipeError, ConnectionResetError):
                pass  # the client gave up (a timeout test)

    return Handler
