"""``scalecomm dashboard``: the fleet live in a browser, or a recording with a time slider.

    scalecomm dashboard                      # http://127.0.0.1:8765/ while a run goes
    scalecomm dashboard --replay run.mcap    # a recording, with a time slider

A node like any tool: it reads the sim's standard topics (``map``, ``fleet/markers``, from
:mod:`scalecomm_ros.fleet_viz`), ``/sim/layout``, ``/sim/kpi``, ``/sim/labels``, ``/sim/status``
and every agent's ``agent/status``, and measures the bytes per second of every topic (of the
per-robot ones, one robot's). :class:`~scalecomm_ros.dashboard_model.FleetModel` makes a frame of
them at most ``--rate`` times a second, and the server streams it to the page as server-sent
events: plain HTTP, one way. The page (``dashboard_page/``: HTML, one script, one style sheet,
package data) draws the map and the markers on a canvas; nothing is fetched from anywhere else
(its Content-Security-Policy says so to the browser too).

The page cannot change the run: the server has no ROS publisher but its drop tally, and the only
requests it serves are GETs of the page's three files and of the stream. Anything else (another
path or method, a query it does not take, a malformed request, a client beyond
``MAX_CLIENTS``) is answered with an HTTP error, dropped and counted (``/dashboard/dropped``, and
on the page). It listens on 127.0.0.1 unless told otherwise (``--host``).
"""

from __future__ import annotations

import argparse
import errno
import json
import math
import sys
import threading
import time
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

PAGE_DIR = Path(__file__).with_name("dashboard_page")
PAGE_FILES = {
    "/": ("index.html", "text/html; charset=utf-8"),
    "/dashboard.js": ("dashboard.js", "text/javascript; charset=utf-8"),
    "/dashboard.css": ("dashboard.css", "text/css; charset=utf-8"),
}
# The page may load only its own files and open only its own stream.
CSP = "default-src 'none'; script-src 'self'; style-src 'self'; connect-src 'self'; img-src 'self'"
DEFAULT_PORT = 8765
MAX_CLIENTS = 8
"""Streams served at once; one more is refused (503): each holds a thread."""
KEEPALIVE_S = 1.0
"""The longest a stream stays silent: a comment line then, so a dead client is noticed."""


class RequestDrops:
    """Requests dropped, by reason; written by the server's threads, read by anyone."""

    def __init__(self):
        self._lock = threading.Lock()
        self.counts: dict[str, int] = {}
        self._fresh: list[tuple[str, str]] = []

    def drop(self, reason: str, detail: str) -> None:
        with self._lock:
            self.counts[reason] = self.counts.get(reason, 0) + 1
            self._fresh.append((reason, detail))
            del self._fresh[:-100]  # a flood of bad requests must not grow this

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self.counts)

    def take_fresh(self) -> list[tuple[str, str]]:
        """The drops since the last call (at most the last 100), for the node's DropCounter."""
        with self._lock:
            fresh, self._fresh = self._fresh, []
            return fresh


class LiveSource:
    """The latest frame of a running fleet; the node sets it, every stream sends it."""

    def __init__(self):
        self.changed = threading.Condition()
        self.version = 0
        self.frame = b""
        self.map = b""
        self.map_version = 0
        self.stopping = False

    def set(self, frame_json: str, map_json: str | None, map_version: int) -> None:
        with self.changed:
            self.frame = frame_json.encode()
            if map_json is not None:
                self.map, self.map_version = map_json.encode(), map_version
            self.version += 1
            self.changed.notify_all()

    def stop(self) -> None:
        with self.changed:
            self.stopping = True
            self.changed.notify_all()

    def check(self, query: dict) -> None:
        if query:
            raise BadQuery("the live stream takes no parameters")

    def serve(self, stream, query: dict) -> None:
        sent_version, sent_map = 0, -1  # version 0: no frame made yet
        while True:
            with self.changed:
                self.changed.wait_for(
                    lambda seen=sent_version: self.version != seen or self.stopping, KEEPALIVE_S
                )
                if self.stopping:
                    return
                version, frame = self.version, self.frame
                map_version, map_json = self.map_version, self.map
            if version == sent_version or not frame:  # nothing new, or no frame made yet
                stream.keepalive()
                continue
            if map_version != sent_map and map_json:
                stream.event("map", map_json)
                sent_map = map_version
            stream.event("frame", frame)
            stream.server_status()
            sent_version = version


class ReplaySource:
    """A recording's frames (:func:`~scalecomm_ros.dashboard_model.replay_frames`); each stream
    plays them from its own ``from`` frame at its own ``speed`` (0: hold that frame)."""

    def __init__(self, replay, name: str):
        self.replay = replay
        self.index = json.dumps(
            {"mode": "replay", "name": name, "frames": len(replay.frames), "times": replay.times}
        ).encode()
        self.stopping = False

    def stop(self) -> None:
        self.stopping = True

    def check(self, query: dict) -> tuple[int, float]:
        """(first frame, speed) of a stream request; BadQuery for anything else."""
        unknown = set(query) - {"from", "speed"}
        if unknown or any(len(v) != 1 for v in query.values()):
            raise BadQuery(f"replay takes from=N&speed=S, got {sorted(query)}")
        try:
            first = int(query.get("from", ["0"])[0])
            speed = float(query.get("speed", ["1"])[0])
        except ValueError:
            raise BadQuery("from must be an integer and speed a number") from None
        if not 0 <= first < len(self.replay.frames) or not (math.isfinite(speed) and speed >= 0):
            raise BadQuery(f"from must be in 0..{len(self.replay.frames) - 1} and speed >= 0")
        return first, speed

    def serve(self, stream, query: dict) -> None:
        first, speed = self.check(query)
        frames, times = self.replay.frames, self.replay.times
        stream.event("index", self.index)
        sent_map = None
        for k in range(first, len(frames)):
            map_version = self.replay.map_versions[k]
            if map_version != sent_map and map_version >= 1:
                stream.event("map", self.replay.maps[map_version - 1].encode())
                sent_map = map_version
            stream.event("frame", f'{{"index":{k},{frames[k][1:]}'.encode())
            stream.server_status()
            if speed == 0:
                break
            if k + 1 < len(frames):
                # As recorded, sped up; a pause in the recording is cut to a second.
                time.sleep(min(max(times[k + 1] - times[k], 0.0) / speed, 1.0))
            if self.stopping:
                return
        while not self.stopping:  # hold the last frame shown until the page moves on
            time.sleep(KEEPALIVE_S)
            stream.keepalive()


class BadQuery(ValueError):
    """A stream request with parameters the source does not take."""


class _ClientGone(Exception):
    pass


class _Stream:
    """Server-sent events on one response."""

    def __init__(self, handler):
        self.handler = handler
        self.status_sent_at = 0.0

    def _write(self, data: bytes) -> None:
        try:
            self.handler.wfile.write(data)
            self.handler.wfile.flush()
        except (BrokenPipeError, ConnectionResetError, TimeoutError) as err:
            raise _ClientGone() from err

    def event(self, name: str, payload: bytes) -> None:
        self._write(b"event: " + name.encode() + b"\ndata: " + payload + b"\n\n")

    def keepalive(self) -> None:
        self._write(b": keepalive\n\n")

    def server_status(self) -> None:
        """Dropped requests and clients, at most once a second."""
        now = time.monotonic()
        if now - self.status_sent_at < 1.0:
            return
        self.status_sent_at = now
        server = self.handler.server
        status = {"dropped": server.drops.snapshot(), "clients": server.clients}
        self.event("server", json.dumps(status).encode())


class DashboardServer(ThreadingHTTPServer):
    """Serves the page and a stream from ``source`` (a LiveSource or a ReplaySource)."""

    daemon_threads = True

    def __init__(self, address: tuple[str, int], source):
        self.source = source
        self.drops = RequestDrops()
        self.clients = 0
        self._clients_lock = threading.Lock()
        super().__init__(address, _Handler)

    def url(self) -> str:
        host, port = self.server_address[:2]
        return f"http://{host}:{port}/"

    def enter(self) -> bool:
        with self._clients_lock:
            if self.clients >= MAX_CLIENTS:
                return False
            self.clients += 1
            return True

    def leave(self) -> None:
        with self._clients_lock:
            self.clients -= 1


class _Handler(BaseHTTPRequestHandler):
    server_version = "scalecomm-dashboard"
    protocol_version = "HTTP/1.0"  # a stream ends with its connection
    _drop_reason = "bad_request"

    def log_message(self, format, *args) -> None:  # noqa: A002 (the base class's name)
        pass  # one line per request on stderr would drown the node's own log

    def send_error(self, code, message=None, explain=None) -> None:
        # Every refusal goes through here, the base class's own (malformed request line,
        # unsupported method) included.
        reason = self._drop_reason
        if code == HTTPStatus.NOT_IMPLEMENTED:
            reason = "bad_method"
        self.server.drops.drop(reason, f"{code} {getattr(self, 'requestline', '')[:80]!r}")
        super().send_error(code, message, explain)

    def _refuse(self, code: HTTPStatus, reason: str, message: str) -> None:
        self._drop_reason = reason
        self.send_error(code, message)

    def do_GET(self) -> None:  # noqa: N802 (http.server's name)
        url = urlsplit(self.path)
        if url.path == "/favicon.ico":  # browsers ask for it unasked: no icon, and no error
            self.send_response(HTTPStatus.NO_CONTENT)
            self.end_headers()
            return None
        if url.path in PAGE_FILES:
            if url.query:
                return self._refuse(HTTPStatus.BAD_REQUEST, "bad_query", "no query here")
            return self._send_file(*PAGE_FILES[url.path])
        if url.path != "/events":
            return self._refuse(HTTPStatus.NOT_FOUND, "unknown_path", "not here")
        query = parse_qs(url.query, keep_blank_values=True, max_num_fields=4)
        self._stream(query)

    def _send_file(self, name: str, content_type: str) -> None:
        body = (PAGE_DIR / name).read_bytes()
        self.send_response(HTTPStatus.OK)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Content-Security-Policy", CSP)
        self.send_header("Cache-Control", "no-store")
        self.end_headers()
        self.wfile.write(body)

    def _stream(self, query: dict) -> None:
        try:
            self.server.source.check(query)
        except BadQuery as err:
            return self._refuse(HTTPStatus.BAD_REQUEST, "bad_query", str(err))
        if not self.server.enter():
            return self._refuse(HTTPStatus.SERVICE_UNAVAILABLE, "too_many_clients", "busy")
        try:
            self.send_response(HTTPStatus.OK)
            self.send_header("Content-Type", "text/event-stream")
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            stream = _Stream(self)
            stream._write(b"retry: 1000\n\n")  # the page reconnects within a second
            self.server.source.serve(stream, query)
        except _ClientGone:
            pass
        finally:
            self.server.leave()


def open_server(host: str, port: int, source) -> DashboardServer:
    """The server bound to ``host:port`` (0: any free port); ValueError if it cannot be."""
    try:
        return DashboardServer((host, port), source)
    except OSError as err:
        if err.errno == errno.EADDRINUSE:
            raise ValueError(
                f"port {port} is in use (another dashboard?); choose one with --port"
            ) from None
        raise ValueError(f"cannot listen on {host}:{port} ({err.strerror or err})") from None


def port_is_free(host: str, port: int) -> bool:
    """Whether a server could listen on ``host:port`` now (the launcher checks before it starts)."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind((host, port))
        except OSError:
            return False
    return True


# -- command line ---------------------------------------------------------------------------


def build_arg_parser(prog: str | None = None) -> argparse.ArgumentParser:
    from scalecomm_ros.help_format import DefaultsHelpFormatter

    parser = argparse.ArgumentParser(
        prog=prog or "scalecomm dashboard",
        description=__doc__.splitlines()[0],
        formatter_class=DefaultsHelpFormatter,
    )
    parser.add_argument("--port", type=int, default=DEFAULT_PORT, help="0: any free port")
    parser.add_argument(
        "--host", default="127.0.0.1", help="address to listen on (another than localhost "
        "lets other machines watch the run)",
    )  # fmt: skip
    parser.add_argument("--replay", metavar="RUN.mcap", help="play a recording instead")
    parser.add_argument("--rate", type=float, default=10.0, help="frames per second at most")
    parser.add_argument(
        "--sample-robot",
        type=int,
        default=0,
        help="the robot whose own topics the bandwidth table measures (for every robot's)",
    )
    return parser


def _check(args) -> None:
    if not 0 <= args.port <= 65535:
        raise ValueError(f"--port must be in 0..65535, got {args.port}")
    if not (math.isfinite(args.rate) and 0 < args.rate <= 60):
        raise ValueError(f"--rate must be in (0, 60] frames per second, got {args.rate}")
    if args.sample_robot < 0:
        raise ValueError("--sample-robot must be >= 0")
    if args.replay and not Path(args.replay).is_file():
        raise ValueError(f"no such recording: {args.replay}")


def _serve_replay(args) -> int:
    from scalecomm_ros.dashboard_model import replay_frames

    replay = replay_frames(args.replay, args.sample_robot)
    server = open_server(args.host, args.port, ReplaySource(replay, Path(args.replay).name))
    print(
        f"dashboard: {server.url()} (replay of {args.replay}: {len(replay.frames)} steps; "
        "Ctrl-C to stop)",
        flush=True,
    )
    try:
        server.serve_forever(poll_interval=0.2)
    except KeyboardInterrupt:
        pass
    finally:
        server.source.stop()
        server.server_close()
    return 0


def _serve_live(args, argv: list[str]) -> int:
    from scalecomm_ros.common import make_executor, run_node, spin_until_shutdown
    from scalecomm_ros.dashboard_node import DashboardNode

    source = LiveSource()
    server = open_server(args.host, args.port, source)
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.2})

    def serve(node: DashboardNode) -> int:
        thread.start()
        print(f"dashboard: {server.url()} (live; Ctrl-C to stop)", flush=True)
        executor = make_executor("events")
        executor.add_node(node)
        spin_until_shutdown(executor, on_error=lambda text: node.drops.drop("executor", text))
        return 0

    try:
        return run_node(
            lambda: DashboardNode(source, server, args.rate, args.sample_robot),
            serve,
            ["dashboard", *argv],
        )
    finally:
        source.stop()
        if thread.is_alive():
            server.shutdown()
        server.server_close()


def main(argv=None, prog=None) -> int:
    from scalecomm_ros.common import parse_own_args, watch_parent

    watch_parent()
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parse_own_args(build_arg_parser(prog), argv)
    try:
        _check(args)
        return _serve_replay(args) if args.replay else _serve_live(args, argv)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
