"""``dpges serve``: the WebGL2 viewer for one model, over HTTP from the standard library.

The server answers from one table, :func:`dpges.web.site.site_files`, built once at start:
URL path -> bytes in memory or a file on disk (opened when requested, by the path the table
holds).  Nothing else can be reached: no directory listing, no mapping of URL paths onto the
file system, so ``..``, ``%2e%2e``, backslashes, NUL bytes, ``//host`` and absolute paths
are refused explicitly (404) although they could not match the table anyway.

* ``GET`` and ``HEAD``; any other method gets 405 with ``Allow: GET, HEAD``.
* ``Range: bytes=a-b``, ``bytes=a-`` and ``bytes=-n`` on every file -> 206 with
  ``Content-Range``; a range past the end -> 416 with ``Content-Range: bytes */size``.  A
  request for several ranges, a malformed ``Range`` or one with ``If-Range`` (the server sends
  no validators, so none can match) is answered with the whole file (200), as RFC 9110 allows.
* Files are streamed in 1 MiB chunks; a client that goes away mid-file is ignored quietly.
* Served on loopback (127.0.0.1) unless ``--host`` says otherwise; there, requests whose
  ``Host`` header names something else than this machine's loopback (a DNS-rebinding page)
  get 403.  Another host prints a warning: the model is then reachable from the network.
"""

from __future__ import annotations

import errno
import ipaddress
import os
import re
import signal
import socket
import socketserver
import stat
import sys
import threading
import urllib.parse
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path, PurePosixPath, PureWindowsPath

from dpges.web.site import SiteFile, site_files

__all__ = ["ServeConfig", "run_serve", "make_server", "validate", "resolve_model", "check_port", "resolve_host",
           "request_key", "parse_range", "UNSATISFIABLE", "PortInUseError", "ViewerServer", "ViewerHandler", "CHUNK"]

CHUNK = 1 << 20
"""Bytes written per chunk when streaming a file."""

MODEL_SUFFIXES = (".ply", ".dpweb")
_SAFE_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]*$")


@dataclass
class ServeConfig:
    """Serve the WebGL2 viewer for a model over HTTP (on this machine's loopback by default).

    Prints the URL to open; serves until Ctrl-C (or SIGTERM).  Only the viewer's files and the
    model can be requested: nothing else beside the model is reachable.
    """

    model: Path = field(metadata={"exists": True})
    """model.ply, a model.dpweb web-format file, or a training output folder (its model.ply)."""
    port: int = field(default=8080, metadata={"min": 0, "max": 65535})
    """TCP port to listen on; 0 picks any free port."""
    host: str = "127.0.0.1"
    """Address to listen on. Anything but loopback (e.g. 0.0.0.0) makes the model reachable from the network."""
    open_browser: bool = False
    """Open the viewer's URL in the default web browser."""
    quiet: bool = False
    """Do not log requests."""
    web_format: bool = True
    """Serve a model.ply as the web format (converted once and cached: surfels stream first and
    draw at once, Gaussians follow chunk by chunk; ~3x fewer bytes).  --no-web-format serves the
    file itself (the page parses PLY too, but GES's layout puts the surfels last)."""


def web_copy(ply: Path) -> Path:
    """The web-format copy of ``ply`` in the user cache (``$XDG_CACHE_HOME/dpges/web``), made when
    missing; keyed by the file's path, size and modification time, so a changed model is redone."""
    import hashlib
    import time

    st = ply.stat()
    key = hashlib.sha1(f"{ply.resolve()}|{st.st_size}|{st.st_mtime_ns}".encode()).hexdigest()[:16]
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "dpges" / "web"
    out = cache / f"{ply.stem}-{key}.dpweb"
    if out.exists():
        return out
    from dpges.render.gl import bounding_sphere
    from dpges.render.model import open_model
    from dpges.scene.pack import pack_gaussians, pack_surfels

    from .export import start_cameras
    from .format import write_dpweb

    t0 = time.perf_counter()
    opened = open_model(ply)  # with the run's config.json beside it: its training cameras start the view
    opened.require_dpges("the browser viewer (serve)")
    ps, pg = pack_surfels(opened.model.surfels), pack_gaussians(opened.model.gaussians)
    cams, up = start_cameras(opened)
    write_dpweb(out, ps, pg, opened.settings, bounds=bounding_sphere(ps, pg), cameras=cams, up=up)
    print(f"dpges serve: converted {ply} to the web format in {time.perf_counter() - t0:.1f} s "
          f"({st.st_size / 1e6:.1f} -> {out.stat().st_size / 1e6:.1f} MB, cached as {out})", file=sys.stderr, flush=True)
    return out


class PortInUseError(OSError):
    """The port is taken; the message says what to do."""


# ------------------------------------------------------------------------------------------------
# validation (before any work)


def check_port(port) -> int:
    if isinstance(port, bool) or not isinstance(port, int):
        raise ValueError(f"--port must be a whole number in 0..65535, got {port!r}")
    if not 0 <= port <= 65535:
        raise ValueError(f"--port must be in 0..65535 (0: any free port), got {port}")
    return port


def resolve_model(path) -> Path:
    """A model file (.ply/.dpweb) or a run folder (-> its model.ply); absolute, links kept."""
    p = Path(path).expanduser()
    if p.is_dir():
        ply = p / "model.ply"
        if not ply.is_file():
            raise FileNotFoundError(f"MODEL {p} is a folder without model.ply; has the training run finished? "
                                    f"(continue it with `dpges train DATA {p} --resume`)")
        p = ply
    elif not p.exists():
        raise FileNotFoundError(f"MODEL {p} does not exist (expected a model.ply, a .dpweb file "
                                f"or a training run folder)")
    elif not p.is_file():
        raise ValueError(f"MODEL {p} is not a regular file")
    elif p.suffix.lower() not in MODEL_SUFFIXES:
        raise ValueError(f"MODEL {p} is not a .ply or .dpweb file (or a training run folder)")
    try:
        with open(p, "rb"):
            pass
    except OSError as exc:
        raise OSError(f"MODEL {p} cannot be read ({exc.strerror or exc})") from None
    return p.absolute()


@dataclass(frozen=True)
class _Bind:
    family: int
    address: tuple
    """What the socket binds to (numeric)."""
    url_host: str
    """How the URL names the server (a wildcard address becomes loopback)."""
    loopback: bool
    names: frozenset
    """Host header names accepted besides loopback ones (the --host as given)."""


def resolve_host(host: str, port: int = 0) -> _Bind:
    if not isinstance(host, str) or not host.strip():
        raise ValueError("--host must not be empty (127.0.0.1: this machine only; 0.0.0.0: every interface)")
    host = host.strip()
    name = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    try:
        infos = socket.getaddrinfo(name, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except (socket.gaierror, UnicodeError) as exc:
        raise ValueError(f"--host {host!r} does not resolve ({getattr(exc, 'strerror', None) or exc})") from None
    infos = [i for i in infos if i[0] in (socket.AF_INET, socket.AF_INET6)]
    if not infos:
        raise ValueError(f"--host {host!r} resolves to no IPv4/IPv6 address")
    family, _, _, _, sockaddr = next((i for i in infos if i[0] == socket.AF_INET), infos[0])
    ip = ipaddress.ip_address(sockaddr[0].split("%", 1)[0])
    if ip.is_unspecified:  # 0.0.0.0 / :: listen everywhere, loopback included: open it there
        url_host = "127.0.0.1" if ip.version == 4 else "[::1]"
    else:
        try:
            ipaddress.ip_address(name)
            url_host = f"[{name}]" if ":" in name else name
        except ValueError:
            url_host = name
    return _Bind(family=family, address=sockaddr, url_host=url_host, loopback=ip.is_loopback,
                 names=frozenset({name.lower().rstrip(".")}))


def validate(cfg: ServeConfig) -> tuple[Path, _Bind]:
    """Check every option (one-line ValueError/FileNotFoundError naming it); -> (model file, bind)."""
    port = check_port(cfg.port)
    model = resolve_model(cfg.model)
    return model, resolve_host(cfg.host, port)


# ------------------------------------------------------------------------------------------------
# request parsing


def request_key(target: str) -> str | None:
    """The site-table key of a request target, or None when it is refused.

    The query and fragment are dropped, the path is percent-decoded once (invalid UTF-8 is
    refused), and anything with ``..``, a backslash, a NUL, a leading ``//`` or otherwise
    absolute (``C:``, no leading ``/``) is refused.  ``/`` -> ``index.html``.
    """
    raw = target.split("#", 1)[0].split("?", 1)[0]
    if not raw.startswith("/") or raw.startswith("//"):
        return None  # "*", "http://host/x" (absolute form), "//host/x"
    try:
        path = urllib.parse.unquote(raw, errors="strict")
    except UnicodeDecodeError:
        return None
    if ".." in path or "\\" in path or "\0" in path or path.startswith("//"):
        return None
    key = path[1:]
    if not key:
        return "index.html"
    if PurePosixPath(key).is_absolute() or PureWindowsPath(key).drive or ":" in key.split("/", 1)[0]:
        return None
    return key


UNSATISFIABLE = "unsatisfiable"
_RANGE = re.compile(r"^\s*bytes\s*=(.*)$", re.IGNORECASE)
_SPEC = re.compile(r"^(\d*)-(\d*)$")


def _int(digits: str) -> int:
    return int(digits) if len(digits) <= 18 else 10 ** 18


def parse_range(header: str | None, size: int):
    """``Range`` header -> None (send everything, 200), (first, last) inclusive (206), or
    :data:`UNSATISFIABLE` (416).  Several ranges and malformed headers give None."""
    if header is None:
        return None
    m = _RANGE.match(header)
    if m is None:
        return None
    specs = [s.strip() for s in m.group(1).split(",") if s.strip()]
    if len(specs) != 1:
        return None  # several ranges (or none): the whole file
    spec = _SPEC.match(specs[0])
    if spec is None or spec.group(0) == "-":
        return None
    first, last = spec.groups()
    if not first:  # suffix: the last n bytes
        n = _int(last)
        if n == 0 or size == 0:
            return UNSATISFIABLE
        return max(0, size - n), size - 1
    start = _int(first)
    end = _int(last) if last else size - 1
    if last and end < start:
        return None  # invalid: ignored
    if start >= size:
        return UNSATISFIABLE
    return start, min(end, size - 1)


# ------------------------------------------------------------------------------------------------
# server


_GONE = (BrokenPipeError, ConnectionResetError, ConnectionAbortedError, TimeoutError)


class ViewerHandler(BaseHTTPRequestHandler):
    """GET/HEAD from the server's site table; nothing else."""

    protocol_version = "HTTP/1.1"
    timeout = 60  # an idle keep-alive connection (or a stalled client) frees its thread after this
    server: "ViewerServer"

    def version_string(self) -> str:
        return "dpges"

    def log_message(self, format, *args):  # noqa: A002 (the base class's name)
        if not self.server.quiet:
            super().log_message(format, *args)

    # -- methods
    def do_GET(self):
        self._serve(head=False)

    def do_HEAD(self):
        self._serve(head=True)

    def __getattr__(self, name):
        # BaseHTTPRequestHandler looks up do_<METHOD>: every other method is not allowed (405)
        if name.startswith("do_"):
            return self._not_allowed
        raise AttributeError(name)

    def _not_allowed(self):
        self._plain(405, "method not allowed", [("Allow", "GET, HEAD")], close=True)

    # -- helpers
    def _common_headers(self, close: bool = False):
        self.send_header("X-Content-Type-Options", "nosniff")
        # a request body we do not read would be taken for the next request: close instead
        if close or self.headers.get("Transfer-Encoding") or self.headers.get("Content-Length", "0").strip() != "0":
            self.close_connection = True
        if self.close_connection:
            self.send_header("Connection", "close")

    def _plain(self, code: int, text: str, headers=(), close: bool = False):
        body = f"{code} {text}\n".encode()
        try:
            self.send_response(code)
            for k, v in headers:
                self.send_header(k, v)
            self.send_header("Content-Type", "text/plain; charset=utf-8")
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-cache")
            self._common_headers(close)
            self.end_headers()
            if self.command != "HEAD":
                self.wfile.write(body)
        except _GONE:
            self.close_connection = True

    def _host_allowed(self) -> bool:
        if not self.server.loopback:
            return True
        host = self.headers.get("Host")
        if host is None:
            return True  # HTTP/1.0
        host = host.strip().lower()
        if host.startswith("["):
            name = host[1:host.find("]")] if "]" in host else host
        else:
            name = host.rsplit(":", 1)[0] if host.count(":") == 1 else host
        name = name.rstrip(".")
        if name == "localhost" or name.endswith(".localhost") or name in self.server.host_names:
            return True
        try:
            return ipaddress.ip_address(name).is_loopback
        except ValueError:
            return False

    def _serve(self, head: bool):
        if not self._host_allowed():
            return self._plain(403, "forbidden: this server answers to its loopback address only")
        key = request_key(self.path)
        entry: SiteFile | None = self.server.files.get(key) if key is not None else None
        if entry is None:
            return self._plain(404, "not found")
        f = None
        try:
            if entry.data is not None:
                size = len(entry.data)
            else:
                try:
                    f = open(entry.path, "rb")
                    st = os.fstat(f.fileno())
                except OSError as exc:
                    self.log_error("cannot open %s: %s", entry.path, exc)
                    return self._plain(404, "not found")
                if not stat.S_ISREG(st.st_mode):
                    return self._plain(404, "not found")
                size = st.st_size
            rng = None if self.headers.get("If-Range") else parse_range(self.headers.get("Range"), size)
            if rng == UNSATISFIABLE:
                return self._plain(416, "range not satisfiable", [("Content-Range", f"bytes */{size}"),
                                                                  ("Accept-Ranges", "bytes")])
            if rng is None:
                start, length, code = 0, size, 200
            else:
                start, length, code = rng[0], rng[1] - rng[0] + 1, 206
            self.send_response(code)
            self.send_header("Content-Type", entry.content_type)
            self.send_header("Content-Length", str(length))
            self.send_header("Accept-Ranges", "bytes")
            if code == 206:
                self.send_header("Content-Range", f"bytes {start}-{start + length - 1}/{size}")
            if key != self.server.model_key:
                self.send_header("Cache-Control", "no-cache")
            self._common_headers()
            self.end_headers()
            if not head:
                self._send_body(entry, f, start, length)
        except _GONE:
            self.close_connection = True
        finally:
            if f is not None:
                f.close()

    def _send_body(self, entry: SiteFile, f, start: int, length: int):
        if entry.data is not None:
            view = memoryview(entry.data)
            for off in range(start, start + length, CHUNK):
                self.wfile.write(view[off:min(off + CHUNK, start + length)])
            return
        f.seek(start)
        remaining = length
        while remaining > 0:
            chunk = f.read(min(CHUNK, remaining))
            if not chunk:  # the file shrank under us: the promised length cannot be kept
                self.log_error("%s ended %d bytes early", entry.path, remaining)
                self.close_connection = True
                return
            self.wfile.write(chunk)
            remaining -= len(chunk)


class ViewerServer(ThreadingHTTPServer):
    """A threading HTTP server (daemon threads) over one site table."""

    daemon_threads = True
    request_queue_size = 128  # a page opens many files at once; 5 (the default) drops SYNs

    def __init__(self, bind: _Bind, files: dict[str, SiteFile], model_key: str | None, quiet: bool):
        self.address_family = bind.family
        self.files = dict(files)
        self.model_key = model_key
        self.quiet = quiet
        self.loopback = bind.loopback
        self.host_names = bind.names
        super().__init__(bind.address, ViewerHandler)

    def server_bind(self):
        # HTTPServer.server_bind also asks DNS for this host's full name, which can hang offline
        socketserver.TCPServer.server_bind(self)
        host, port = self.server_address[:2]
        self.server_name, self.server_port = host, port

    def handle_error(self, request, client_address):
        if isinstance(sys.exc_info()[1], _GONE):
            return  # the client went away
        super().handle_error(request, client_address)


def _url_name(model: Path) -> str:
    """The model's URL name: its own when it is plain, else model.<suffix>."""
    name = model.name
    if _SAFE_NAME.match(name) and ".." not in name:
        return name
    return "model" + model.suffix.lower()


def make_server(model_path, host: str = "127.0.0.1", port: int = 0, quiet: bool = True, *,
                files: dict[str, SiteFile] | None = None) -> tuple[ViewerServer, str]:
    """Bind a server for the viewer of ``model_path`` -> (server, its URL).

    Call ``server.serve_forever()`` (in a thread for tests), later ``server.shutdown()`` and
    ``server.server_close()``.  ``files`` replaces the site table (default: ``site_files``).
    Raises ValueError/FileNotFoundError for bad options and :class:`PortInUseError`.
    """
    port = check_port(port)
    model = resolve_model(model_path) if model_path is not None else None
    bind = resolve_host(host, port)
    model_key = _url_name(model) if model is not None else None
    if files is None:
        files = site_files(model, model_key)
    try:
        server = ViewerServer(bind, files, model_key, quiet)
    except OSError as exc:
        if exc.errno == errno.EADDRINUSE:
            raise PortInUseError(f"port {port} is in use: pass --port 0 for any free port or another number") from None
        if exc.errno == errno.EACCES:
            raise PortInUseError(f"port {port} needs privileges to listen on: pass --port 0 for any free port "
                                 f"or a number above 1023") from None
        if exc.errno == errno.EADDRNOTAVAIL:
            raise ValueError(f"--host {host!r} is not an address of this machine") from None
        raise
    url = f"http://{bind.url_host}:{server.server_address[1]}/"
    server.url = url
    return server, url


def run_serve(cfg: ServeConfig) -> int:
    model, bind = validate(cfg)
    if not bind.loopback:
        print(f"dpges serve: warning: listening on {cfg.host}, not loopback: the model is reachable from the network",
              file=sys.stderr, flush=True)
    server, url = make_server(model, cfg.host, cfg.port, quiet=cfg.quiet)  # the port is checked before any work
    if cfg.web_format and model.suffix.lower() == ".ply":
        try:
            model = web_copy(model)
        except BaseException:
            server.server_close()
            raise
        server.model_key = "model.dpweb"
        server.files = site_files(model, server.model_key)
    if "index.html" not in server.files:
        print("dpges serve: warning: the viewer's files (dpges/web/static/index.html) are missing; "
              "only the shaders and the model are served", file=sys.stderr, flush=True)
    # SIGTERM stops the loop from another thread (shutdown() waits for serve_forever to return, so it
    # cannot run in the signal handler, which runs on the thread serving)
    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, lambda signum, frame: threading.Thread(
            target=server.shutdown, daemon=True).start())
    try:
        size_mb = server.files[server.model_key].size() / 1e6
        print(f"dpges serve: {model.name} ({size_mb:.1f} MB) at {url}  (Ctrl-C to stop)", flush=True)
        if cfg.open_browser:
            import webbrowser

            threading.Thread(target=webbrowser.open, args=(url,), daemon=True).start()
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
        server.server_close()
    print("dpges serve: stopped", flush=True)
    return 0
