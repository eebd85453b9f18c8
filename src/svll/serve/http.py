"""The HTTP front of the planner service, on the standard library's ``ThreadingHTTPServer``.

One thread a connection, at most ``limits.max_connections`` of them (past that: 503 and close); a
client gets ``limits.request_timeout_s`` to send its request (408 for a body that does not arrive, a
close for headers that do not) and an idle keep-alive connection is closed after as long; a client
that disconnects before its answer costs a debug log line, not a traceback.
"""

from __future__ import annotations

import json
import logging
import sys
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

from svll.serve.requests import HTTPError
from svll.serve.service import PlannerService

log = logging.getLogger(__name__)


_POST = {"/v1/plan": "plan", "/v1/chat/completions": "chat"}
_GET = {"/health": "health", "/v1/models": "models"}


class _Handler(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"
    server_version = "svll-serve"
    timeout: float  # the socket timeout: limits.request_timeout_s, set on the subclass made per server
    service: PlannerService  # set on the subclass made per server
    server: _Server

    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 - the base class's name
        log.debug("%s %s", self.address_string(), format % args)

    def _send(self, status: int, obj: Mapping[str, Any], *, close: bool = False) -> None:
        data = json.dumps(obj).encode("utf-8")
        self.send_response(status)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(data)))
        if close:
            self.send_header("Connection", "close")
            self.close_connection = True
        self.end_headers()
        self.wfile.write(data)

    def _error(self, err: HTTPError, *, close: bool = False) -> None:
        self._send(err.status, {"error": {"message": err.message, "type": err.kind, "code": err.status}}, close=close)

    def _path(self) -> str:
        return self.path.split("?", 1)[0].rstrip("/") or "/"

    def _read_body(self, length: int) -> bytes | None:
        """The body, which must arrive within ``request_timeout_s`` in all (None: the client went away)."""
        deadline = time.monotonic() + self.service.limits.request_timeout_s
        chunks, left = [], length
        try:
            while left:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise TimeoutError
                self.connection.settimeout(remaining)
                chunk = self.rfile.read1(min(left, 1 << 16))
                if not chunk:
                    return None
                chunks.append(chunk)
                left -= len(chunk)
        finally:
            self.connection.settimeout(self.timeout)
        return b"".join(chunks)

    def do_GET(self) -> None:  # noqa: N802 - http.server's name
        path = self._path()
        if path in _GET:
            body = getattr(self.service, _GET[path])()
            if path == "/health":
                body["connections"] = self.server.connections
            return self._send(200, body)
        if path in _POST:
            return self._error(HTTPError(405, f"use POST for {path}"))
        self._error(HTTPError(404, f"no endpoint {path}; try POST /v1/plan, POST /v1/chat/completions, GET /health"))

    def do_POST(self) -> None:  # noqa: N802
        path = self._path()
        if path not in _POST:
            code, why = (405, f"use GET for {path}") if path in _GET else (404, f"no endpoint {path}")
            return self._error(HTTPError(code, why), close=True)
        length_header = self.headers.get("Content-Length")
        if length_header is None:
            return self._error(HTTPError(411, "a Content-Length header is required"), close=True)
        try:
            length = int(length_header)
            if length < 0:
                raise ValueError
        except ValueError:
            return self._error(HTTPError(400, "a bad Content-Length header"), close=True)
        limit = self.service.limits.max_request_bytes
        if length > limit:
            return self._error(HTTPError(413, f"the request body is larger than {limit} bytes"), close=True)
        try:
            raw = self._read_body(length)
        except TimeoutError:
            timeout = self.service.limits.request_timeout_s
            return self._error(HTTPError(408, f"the request body did not arrive within {timeout:g} s"), close=True)
        if raw is None:  # the client went away mid-body
            self.close_connection = True
            return None
        try:
            body = json.loads(raw.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            return self._error(HTTPError(400, f"the body is not JSON: {exc}"))
        if not isinstance(body, dict):
            return self._error(HTTPError(400, "the body must be a JSON object"))
        try:
            answer = getattr(self.service, _POST[path])(body)
        except HTTPError as err:
            return self._error(err)
        except Exception as exc:  # noqa: BLE001 - one bad request must not stop the server
            log.exception("request failed")
            return self._error(HTTPError(500, f"{type(exc).__name__}: {exc}", "server_error"))
        self._send(200, answer)  # a client gone by now is the server's handle_error's (a debug line)


def _busy_answer() -> bytes:
    body = json.dumps({"error": {"message": "the server is at its connection limit; retry later",
                                 "type": "server_error", "code": 503}}).encode()
    head = ("HTTP/1.1 503 Service Unavailable\r\nContent-Type: application/json\r\n"
            f"Content-Length: {len(body)}\r\nConnection: close\r\n\r\n")
    return head.encode() + body


class _Server(ThreadingHTTPServer):
    """``ThreadingHTTPServer`` with a bound on connection threads and quiet client disconnects."""

    daemon_threads = True
    block_on_close = False  # closing does not wait for stalled clients (they time out on their own)
    request_queue_size = 128  # the listen backlog (socketserver's 5 drops connections under a burst: 1 s retries)

    def __init__(self, address: tuple[str, int], handler: type[_Handler], max_connections: int) -> None:
        self._slots = threading.BoundedSemaphore(max_connections)
        self._count_lock = threading.Lock()
        self.connections = 0
        super().__init__(address, handler)

    def process_request(self, request: Any, client_address: Any) -> None:
        if not self._slots.acquire(blocking=False):
            try:
                request.sendall(_busy_answer())
            except OSError:
                pass
            self.shutdown_request(request)
            return
        with self._count_lock:
            self.connections += 1
        try:
            super().process_request(request, client_address)
        except BaseException:  # the thread did not start: give its slot back
            self._release()
            raise

    def process_request_thread(self, request: Any, client_address: Any) -> None:
        try:
            super().process_request_thread(request, client_address)
        finally:
            self._release()

    def _release(self) -> None:
        with self._count_lock:
            self.connections -= 1
        self._slots.release()

    def handle_error(self, request: Any, client_address: Any) -> None:
        exc = sys.exc_info()[1]
        if isinstance(exc, (ConnectionError, TimeoutError)):  # the client went away or stalled
            log.debug("%s: %s", client_address, exc)
            return
        log.exception("a connection from %s failed", client_address)


@dataclass
class RunningServer:
    """A service listening in a background thread (:func:`start_server`)."""

    service: PlannerService
    httpd: ThreadingHTTPServer
    thread: threading.Thread

    @property
    def url(self) -> str:
        """``http://HOST:PORT`` (the port an ephemeral ``port=0`` got)."""
        host, port = self.httpd.server_address[:2]
        return f"http://{host}:{port}"

    def close(self) -> None:
        """Stop listening, then stop the batch worker."""
        self.httpd.shutdown()
        self.httpd.server_close()
        self.thread.join(timeout=10)
        self.service.close()


def make_server(service: PlannerService, host: str = "127.0.0.1", port: int = 8000) -> ThreadingHTTPServer:
    """An HTTP server for ``service`` (not started), with ``service.limits``' timeout and connection bound."""
    limits = service.limits
    handler = type("Handler", (_Handler,), {"service": service, "timeout": limits.request_timeout_s})
    return _Server((host, port), handler, limits.max_connections)


def start_server(service: PlannerService, host: str = "127.0.0.1", port: int = 0) -> RunningServer:
    """Serve ``service`` from a background thread (``port=0``: an ephemeral port, see ``.url``)."""
    httpd = make_server(service, host, port)
    thread = threading.Thread(target=httpd.serve_forever, name="svll-serve", daemon=True)
    thread.start()
    return RunningServer(service, httpd, thread)
