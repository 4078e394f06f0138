"""A real OpenAI-compatible chat-completions server that serves recorded answers.

:class:`RecordedChatServer` is an :class:`http.server.ThreadingHTTPServer` bound
to ``127.0.0.1`` on a free port, running in a background thread. It speaks
``POST /v1/chat/completions`` with the OpenAI response shape and answers from a
script of :class:`Reply` items (first request gets the first reply, and so on)
or from a ``responder`` function of the request. Replies can be well-formed
answers or faults: an HTTP error status with ``Retry-After``, a body that is not
JSON, a *truncated* body (``Content-Length`` larger than what is sent, then the
connection closes), or a *slow* reply that sleeps before answering. Every
request body and its headers are recorded in :attr:`RecordedChatServer.requests`.

It backs the tests of :mod:`teamdfa.extract.lmm`, and lets users replay recorded
model answers offline (point ``LMMConfig.base_url`` at :attr:`base_url`).

Examples:
    >>> import json, urllib.request
    >>> with RecordedChatServer([Reply("hello")]) as server:
    ...     request = urllib.request.Request(
    ...         server.base_url + "/chat/completions",
    ...         data=json.dumps({"model": "m", "messages": []}).encode(),
    ...         headers={"Content-Type": "application/json"},
    ...     )
    ...     with urllib.request.urlopen(request, timeout=5) as response:
    ...         body = json.load(response)
    >>> body["choices"][0]["message"]["content"]
    'hello'
    >>> len(server.requests)
    1
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

__all__ = ["RecordedChatServer", "RecordedRequest", "Reply"]


@dataclass(frozen=True)
class Reply:
    """One scripted server reply.

    Attributes:
        content: the assistant message text (ignored when ``body`` is given).
        status: HTTP status code; a non-2xx status sends an OpenAI-style error body.
        delay_s: seconds to sleep before answering (a slow server).
        headers: extra response headers, e.g. ``{"Retry-After": "0"}``.
        body: raw response bytes sent instead of the JSON envelope (malformed bodies).
        truncate: send only the first half of the body while announcing its full
            ``Content-Length``, then close the connection.
        finish_reason: the ``finish_reason`` of the choice (``"length"`` = cut off).
    """

    content: str = ""
    status: int = 200
    delay_s: float = 0.0
    headers: Mapping[str, str] = field(default_factory=dict)
    body: bytes | None = None
    truncate: bool = False
    finish_reason: str = "stop"


@dataclass(frozen=True)
class RecordedRequest:
    """What the server received: the request path, headers and parsed JSON body."""

    path: str
    headers: Mapping[str, str]
    body: Any

    @property
    def messages(self) -> list[dict]:
        """The chat messages of the request (empty if the body had none)."""
        if isinstance(self.body, dict) and isinstance(self.body.get("messages"), list):
            return self.body["messages"]
        return []


class RecordedChatServer:
    """An OpenAI-compatible chat server on 127.0.0.1 answering from a script.

    Args:
        script: replies served in order, one per request. When the script is
            exhausted the server answers 500 ``"script exhausted"``.
        responder: instead of a script, a function from the request body (parsed
            JSON) to a :class:`Reply`; lets a recording be replayed by prompt.
        model: the model name reported in responses.

    Use it as a context manager (``with RecordedChatServer(...) as server``) or
    call :meth:`start` and :meth:`close`.
    """

    def __init__(
        self,
        script: Iterable[Reply] = (),
        *,
        responder: Callable[[Any], Reply] | None = None,
        model: str = "recorded",
    ) -> None:
        self._script = list(script)
        self._responder = responder
        self.model = model
        self.requests: list[RecordedRequest] = []
        self._lock = threading.Lock()
        self._httpd: ThreadingHTTPServer | None = None
        self._thread: threading.Thread | None = None

    # ----------------------------------------------------------------- lifecycle
    def start(self) -> RecordedChatServer:
        """Bind a free port on 127.0.0.1 and serve in a daemon thread."""
        handler = _make_handler(self)
        httpd = ThreadingHTTPServer(("127.0.0.1", 0), handler)
        httpd.daemon_threads = True
        httpd.block_on_close = False
        self._httpd = httpd
        self._thread = threading.Thread(
            target=httpd.serve_forever, kwargs={"poll_interval": 0.05}, name="chat-server",
            daemon=True,
        )  # fmt: skip
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop serving and release the port."""
        if self._httpd is not None:
            self._httpd.shutdown()
            self._httpd.server_close()
            self._httpd = None
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None

    def __enter__(self) -> RecordedChatServer:
        return self.start()

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    @property
    def port(self) -> int:
        """The bound TCP port."""
        if self._httpd is None:
            raise RuntimeError("the server is not running; call start() first")
        return self._httpd.server_address[1]

    @property
    def base_url(self) -> str:
        """``http://127.0.0.1:<port>/v1``, the value for ``LMMConfig.base_url``."""
        return f"http://127.0.0.1:{self.port}/v1"

    # ------------------------------------------------------------------- replies
    def add(self, *replies: Reply) -> None:
        """Append replies to the script."""
        with self._lock:
            self._script.extend(replies)

    def _next_reply(self, body: Any) -> Reply:
        if self._responder is not None:
            return self._responder(body)
        with self._lock:
            if self._script:
                return self._script.pop(0)
        return Reply(status=500, content="script exhausted")

    def _record(self, request: RecordedRequest) -> None:
        with self._lock:
            self.requests.append(request)


def _envelope(reply: Reply, model: str, serial: int) -> bytes:
    if reply.status >= 400:
        payload: dict[str, Any] = {
            "error": {"message": reply.content or "error", "type": "server_error", "code": None}
        }
    else:
        payload = {
            "id": f"chatcmpl-recorded-{serial}",
            "object": "chat.completion",
            "created": 0,
            "model": model,
            "choices": [
                {
                    "index": 0,
                    "message": {"role": "assistant", "content": reply.content},
                    "finish_reason": reply.finish_reason,
                }
            ],
            "usage": {"prompt_tokens": 0, "completion_tokens": 0, "total_tokens": 0},
        }
    return json.dumps(payload).encode("utf-8")


def _make_handler(server: RecordedChatServer) -> type[BaseHTTPRequestHandler]:
    class Handler(BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"

        def log_message(self, format: str, *args: object) -> None:  # silence stderr
            pass

        def do_POST(self) -> None:
            length = int(self.headers.get("Content-Length") or 0)
            raw = self.rfile.read(length) if length else b""
            try:
                body = json.loads(raw.decode("utf-8")) if raw else None
            except (UnicodeDecodeError, json.JSONDecodeError):
                body = None
            server._record(RecordedRequest(self.path, dict(self.headers.items()), body))
            if self.path.rstrip("/") not in ("/v1/chat/completions", "/chat/completions"):
                self._send(Reply(status=404, content=f"no route {self.path}"), 0)
                return
            reply = server._next_reply(body)
            if reply.delay_s:
                time.sleep(reply.delay_s)
            self._send(reply, len(server.requests))

        def _send(self, reply: Reply, serial: int) -> None:
            data = reply.body if reply.body is not None else _envelope(reply, server.model, serial)
            try:
                self.send_response(reply.status)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                for name, value in reply.headers.items():
                    self.send_header(name, value)
                if reply.truncate:
                    self.send_header("Connection", "close")
                self.end_headers()
                if reply.truncate:
                    self.wfile.write(data[: len(data) // 2])
                    self.wfile.flush()
                    self.close_connection = True
                else:
                    self.wfile.write(data)
            except (BrokenPipeError, ConnectionResetError):
                # The client gave up (a slow reply past its timeout): nothing to do.
                self.close_connection = True

    return Handler
