"""``dpges serve``: the site table is the whitelist, ranges, methods, concurrency, the CLI."""

from __future__ import annotations

import concurrent.futures
import hashlib
import http.client
import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from dpges.web import serve as serve_mod
from dpges.web.serve import (UNSATISFIABLE, PortInUseError, ServeConfig, make_server, parse_range, request_key,
                             resolve_host, run_serve, validate)
from dpges.render.glsl import SHADER_DIR
from dpges.web.site import STATIC_DIR, SiteFile, site_files

SECRET = b"TOP-SECRET-7f3a9c"
MODEL_SIZE = 3 * 1024 * 1024 + 12345  # several chunks, not a multiple of one
INDEX = b"<!doctype html><title>dpges viewer</title>"


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A fake run folder: model.ply (random bytes) beside files that must never be served."""
    root = tmp_path_factory.mktemp("serve") / "run"
    (root / "checkpoints").mkdir(parents=True)
    (root / "model.ply").write_bytes(os.urandom(MODEL_SIZE))
    (root / "secret.txt").write_bytes(SECRET)
    (root / "config.json").write_bytes(b'{"secret": "' + SECRET + b'"}')
    (root / "checkpoints" / "latest.pt").write_bytes(SECRET)
    (root.parent / "secret.txt").write_bytes(SECRET)
    (root.parent / "secret").write_bytes(SECRET)
    return root


@pytest.fixture(scope="module")
def model_bytes(run_dir):
    return (run_dir / "model.ply").read_bytes()


@pytest.fixture(scope="module")
def server(run_dir, tmp_path_factory):
    """The server on a free port, its site table plus a test index.html and viewer.js on disk."""
    model = run_dir / "model.ply"
    static = tmp_path_factory.mktemp("static")
    js, index = static / "viewer.js", static / "index.html"
    js.write_bytes(b"export const x = 1;\n" * 1000)
    index.write_bytes(INDEX)
    files = site_files(model)
    files["index.html"] = SiteFile(path=index)
    files["viewer.js"] = SiteFile(path=js)
    srv, url = make_server(model, "127.0.0.1", 0, quiet=True, files=files)
    t = threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    t.start()
    yield srv, url
    srv.shutdown()
    srv.server_close()
    t.join(5)


def _request(srv, method, path, headers=None, body=None, raw_path=False):
    """(status, headers dict (lower-case names), body) of one request on a fresh connection."""
    host, port = srv.server_address[:2]
    conn = http.client.HTTPConnection(host, port, timeout=10)
    try:
        if raw_path:  # send the request line as is (http.client would refuse some targets)
            conn.putrequest(method, path, skip_accept_encoding=True)
            for k, v in (headers or {}).items():
                conn.putheader(k, v)
            conn.endheaders()
        else:
            conn.request(method, path, body=body, headers=headers or {})
        resp = conn.getresponse()
        data = resp.read()
        return resp.status, {k.lower(): v for k, v in resp.getheaders()}, data
    finally:
        conn.close()


def _get(srv, path, **kw):
    return _request(srv, "GET", path, **kw)


# ------------------------------------------------------------------------------------------------
# pure functions


def test_request_key():
    assert request_key("/") == "index.html"
    assert request_key("/?x=1") == "index.html"
    assert request_key("/shaders/peel.frag?v=2#top") == "shaders/peel.frag"
    assert request_key("/my%20model.ply") == "my model.ply"
    for bad in ["/../README.md", "/%2e%2e/etc/passwd", "/%2E%2E%2Fsecret.txt", "//etc/passwd", "/%2F/etc/passwd",
                "/shaders/../../x", "/a\\b", "/a%5cb", "/a%00b", "*", "http://evil/x", "etc/passwd", "/C:/x",
                "/c:%5cwindows", "/%ff"]:
        assert request_key(bad) is None, bad


@pytest.mark.parametrize("header, size, expect", [
    ("bytes=0-9", 100, (0, 9)),
    ("bytes=10-", 100, (10, 99)),
    ("bytes=-10", 100, (90, 99)),
    ("bytes=-1000", 100, (0, 99)),
    ("bytes=90-1000", 100, (90, 99)),
    ("BYTES = 5-5", 100, (5, 5)),
    ("bytes=100-", 100, UNSATISFIABLE),
    ("bytes=100-200", 100, UNSATISFIABLE),
    ("bytes=-0", 100, UNSATISFIABLE),
    ("bytes=0-", 0, UNSATISFIABLE),
    ("bytes=99999999999999999999999999-", 100, UNSATISFIABLE),
    ("bytes=0-1,5-6", 100, None),  # several ranges: the whole file
    ("bytes=9-1", 100, None),  # invalid: ignored
    ("bytes=-", 100, None),
    ("items=0-1", 100, None),
    ("bytes=a-b", 100, None),
    (None, 100, None),
])
def test_parse_range(header, size, expect):
    assert parse_range(header, size) == expect


# ------------------------------------------------------------------------------------------------
# files


def test_site_table_is_only_the_site(run_dir):
    files = site_files(run_dir / "model.ply")
    for key, entry in files.items():
        assert not key.startswith("/") and ".." not in key and "\\" not in key
        if entry.path is not None:
            p = Path(entry.path)
            assert p.is_file() and not p.is_symlink()
            # the viewer (static/), the shaders, or the model itself: never another file beside the model
            assert p == run_dir / "model.ply" or p.parent in (STATIC_DIR, SHADER_DIR), key
    assert "model.ply" in files and "config.json" not in files and "secret.txt" not in files
    assert not any(k.startswith("checkpoints") for k in files)


def test_files_are_served(server, model_bytes):
    srv, url = server
    assert re.fullmatch(r"http://127\.0\.0\.1:\d+/", url)
    status, h, body = _get(srv, "/")
    assert status == 200 and body == INDEX and h["content-type"].startswith("text/html")
    assert h["cache-control"] == "no-cache" and h["x-content-type-options"] == "nosniff"

    status, h, body = _get(srv, "/programs.json")
    assert status == 200 and h["content-type"] == "application/json"
    assert "peel.frag" in json.dumps(json.loads(body)["programs"])

    shader = (Path(serve_mod.__file__).parents[1] / "render" / "shaders" / "peel.frag").read_bytes()
    status, h, body = _get(srv, "/shaders/peel.frag")
    assert status == 200 and body == shader and int(h["content-length"]) == len(shader)

    status, h, body = _get(srv, "/viewer-config.json?cache=1")
    assert status == 200 and json.loads(body) == {"url": "model.ply"}

    status, h, body = _get(srv, "/viewer.js")
    assert status == 200 and body == b"export const x = 1;\n" * 1000 and h["content-type"].startswith("text/javascript")

    status, h, body = _get(srv, "/model.ply")
    assert status == 200 and body == model_bytes
    assert int(h["content-length"]) == MODEL_SIZE and h["accept-ranges"] == "bytes"
    assert h["content-type"] == "application/octet-stream" and "cache-control" not in h
    assert h["x-content-type-options"] == "nosniff"


def test_ranges(server, model_bytes):
    srv, _ = server
    size = len(model_bytes)
    status, h, body = _get(srv, "/model.ply", headers={"Range": "bytes=100-1099"})
    assert status == 206 and body == model_bytes[100:1100]
    assert h["content-range"] == f"bytes 100-1099/{size}" and h["content-length"] == "1000"

    start = size - (1 << 20) - 7  # crosses a chunk boundary to the end
    status, h, body = _get(srv, "/model.ply", headers={"Range": f"bytes={start}-"})
    assert status == 206 and body == model_bytes[start:] and h["content-range"] == f"bytes {start}-{size - 1}/{size}"

    status, h, body = _get(srv, "/model.ply", headers={"Range": "bytes=-500"})
    assert status == 206 and body == model_bytes[-500:] and h["content-range"] == f"bytes {size - 500}-{size - 1}/{size}"

    status, h, body = _get(srv, "/model.ply", headers={"Range": f"bytes={size}-"})
    assert status == 416 and h["content-range"] == f"bytes */{size}" and model_bytes[:16] not in body

    status, h, body = _get(srv, "/model.ply", headers={"Range": "bytes=0-1,5-9"})  # several: the whole file
    assert status == 200 and body == model_bytes

    status, h, body = _get(srv, "/model.ply", headers={"Range": "bytes=0-9", "If-Range": '"x"'})
    assert status == 200 and len(body) == size

    status, h, body = _get(srv, "/programs.json", headers={"Range": "bytes=0-0"})  # in-memory entries too
    assert status == 206 and body == b"{"

    status, h, body = _request(srv, "HEAD", "/model.ply")
    assert status == 200 and body == b"" and int(h["content-length"]) == size and h["accept-ranges"] == "bytes"
    status, h, body = _request(srv, "HEAD", "/model.ply", headers={"Range": "bytes=-10"})
    assert status == 206 and body == b"" and h["content-length"] == "10"


@pytest.mark.parametrize("path", [
    "/../README.md", "/%2e%2e/%2e%2e/etc/passwd", "/%2E%2E%2Fsecret.txt", "//etc/passwd", "/shaders/../../secret.txt",
    "/static/../secret", "/secret.txt", "/config.json", "/checkpoints/latest.pt", "/run/secret.txt", "/etc/passwd",
    "/shaders/", "/shaders", "/static/", "/static", "/..%2fsecret.txt", "/%5c..%5csecret.txt", "/secret.txt%00.ply",
    "/model.ply/", "/./model.ply/../secret.txt", "/index.html/..", "/%252e%252e/secret.txt",
])
def test_refused(server, path):
    srv, _ = server
    status, h, body = _get(srv, path, raw_path=True)
    assert status == 404, path
    assert SECRET not in body and b"root:" not in body and b"<a href" not in body.lower()
    assert h["content-type"].startswith("text/plain")


def test_methods(server):
    srv, _ = server
    for method in ["POST", "PUT", "DELETE", "OPTIONS", "PATCH", "BREW"]:
        status, h, body = _request(srv, method, "/model.ply", body=b"x" * 10)
        assert status == 405 and h["allow"] == "GET, HEAD", method


def test_keep_alive_and_body_after_405(server, model_bytes):
    srv, _ = server
    host, port = srv.server_address[:2]
    conn = http.client.HTTPConnection(host, port, timeout=10)
    try:
        for _ in range(3):  # several requests on one connection
            conn.request("GET", "/viewer-config.json")
            r = conn.getresponse()
            assert r.status == 200 and json.loads(r.read()) == {"url": "model.ply"}
        conn.request("GET", "/model.ply", headers={"Range": "bytes=0-99"})
        r = conn.getresponse()
        assert r.status == 206 and r.read() == model_bytes[:100]
    finally:
        conn.close()


def test_dns_rebinding_host_refused(server):
    srv, _ = server
    status, _, body = _get(srv, "/model.ply", headers={"Host": "evil.example:8080"})
    assert status == 403 and len(body) < 200
    for host in ["localhost:1", "127.0.0.1", "[::1]:8080", "viewer.localhost"]:
        status, _, _ = _request(srv, "HEAD", "/model.ply", headers={"Host": host})
        assert status == 200, host


def test_concurrent_model_requests(server, model_bytes):
    srv, _ = server
    want = hashlib.sha256(model_bytes).hexdigest()

    def fetch(i):
        if i % 4 == 3:  # some ranged
            status, _, body = _get(srv, "/model.ply", headers={"Range": f"bytes={i * 1000}-"})
            return status == 206 and body == model_bytes[i * 1000:]
        status, _, body = _get(srv, "/model.ply")
        return status == 200 and hashlib.sha256(body).hexdigest() == want

    with concurrent.futures.ThreadPoolExecutor(32) as pool:
        results = list(pool.map(fetch, range(100)))
    assert all(results) and len(results) == 100


def test_client_disconnect_mid_file_is_quiet(server, model_bytes, capfd):
    srv, _ = server
    for _ in range(5):
        s = socket.create_connection(srv.server_address[:2], timeout=5)
        s.sendall(b"GET /model.ply HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
        s.recv(4096)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, b"\x01\x00\x00\x00\x00\x00\x00\x00")  # RST on close
        s.close()
    time.sleep(0.3)
    status, _, body = _get(srv, "/model.ply", headers={"Range": "bytes=0-9"})  # still serving
    assert status == 206 and body == model_bytes[:10]
    err = capfd.readouterr().err
    assert "Traceback" not in err


def test_model_name_in_table_is_url_safe(tmp_path):
    odd = tmp_path / "my run#2?.PLY"
    odd.write_bytes(b"ply\n")
    srv, _ = make_server(odd, "127.0.0.1", 0)
    try:
        assert srv.model_key == "model.ply" and "model.ply" in srv.files
        assert json.loads(srv.files["viewer-config.json"].data) == {"url": "model.ply"}
    finally:
        srv.server_close()
    plain = tmp_path / "lego_v2.dpweb"
    plain.write_bytes(b"x")
    srv, _ = make_server(plain, "127.0.0.1", 0)
    try:
        assert srv.model_key == "lego_v2.dpweb" and srv.files["lego_v2.dpweb"].path == plain
    finally:
        srv.server_close()


# ------------------------------------------------------------------------------------------------
# options and the command


def test_validate_options(run_dir, tmp_path):
    model, bind = validate(ServeConfig(model=run_dir))  # a run folder -> its model.ply
    assert model == run_dir / "model.ply" and bind.loopback and bind.url_host == "127.0.0.1"
    (run_dir / "web").mkdir(exist_ok=True)
    (run_dir / "web" / "model.dpweb").write_bytes(b"x")
    assert validate(ServeConfig(model=run_dir))[0] == run_dir / "model.ply"

    with pytest.raises(FileNotFoundError, match="MODEL .*does not exist"):
        validate(ServeConfig(model=tmp_path / "missing.ply"))
    with pytest.raises(FileNotFoundError, match="MODEL .*without model.ply"):
        validate(ServeConfig(model=tmp_path))
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(ValueError, match="MODEL .*not a .ply or .dpweb"):
        validate(ServeConfig(model=tmp_path / "notes.txt"))
    for port in (-1, 65536, 10 ** 6):
        with pytest.raises(ValueError, match="--port"):
            validate(ServeConfig(model=run_dir, port=port))
    with pytest.raises(ValueError, match="--host"):
        validate(ServeConfig(model=run_dir, host="no-such-host.invalid"))
    with pytest.raises(ValueError, match="--host"):
        validate(ServeConfig(model=run_dir, host=""))
    assert not resolve_host("0.0.0.0").loopback and resolve_host("0.0.0.0").url_host == "127.0.0.1"
    assert resolve_host("localhost").loopback


def test_port_in_use(run_dir):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        with pytest.raises(PortInUseError, match=f"port {port} is in use: pass --port 0"):
            make_server(run_dir / "model.ply", "127.0.0.1", port)


def _with_serve_command(monkeypatch):
    from dpges import cli

    monkeypatch.setitem(cli.COMMANDS, "serve", ("dpges.web.serve", "ServeConfig", "run_serve", "serve the viewer"))
    return cli.main


def test_cli_errors_are_one_line(monkeypatch, capsys, tmp_path, run_dir):
    main = _with_serve_command(monkeypatch)
    assert main(["serve", str(tmp_path / "missing.ply")]) != 0
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err and "MODEL" in err

    assert main(["serve", str(run_dir), "--port", "70000"]) != 0
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "--port" in err

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        assert main(["serve", str(run_dir), "--port", str(port)]) != 0
    err = capsys.readouterr().err
    assert err.strip() == f"dpges serve: error: port {port} is in use: pass --port 0 for any free port or another number"

    with pytest.raises(SystemExit):
        main(["serve", "--help"])
    out = capsys.readouterr().out
    assert "--port" in out and "--host" in out and "--open-browser" in out and "--quiet" in out


def test_run_serve_in_a_subprocess(run_dir, model_bytes):
    code = ("import sys; from dpges.web.serve import ServeConfig, run_serve; "
            f"sys.exit(run_serve(ServeConfig(model={str(run_dir)!r}, port=0, quiet=True, web_format=False)))")
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        m = re.search(r"(http://127\.0\.0\.1:(\d+)/)", line)
        assert m, (line, proc.stderr.read() if proc.poll() is not None else "")
        conn = http.client.HTTPConnection("127.0.0.1", int(m.group(2)), timeout=10)
        conn.request("GET", "/model.ply", headers={"Range": "bytes=0-99"})
        r = conn.getresponse()
        assert r.status == 206 and r.read() == model_bytes[:100]
        conn.close()
        stop = threading.Event()

        def hammer():  # requests in flight while the signal arrives
            while not stop.is_set():
                try:
                    c = http.client.HTTPConnection("127.0.0.1", int(m.group(2)), timeout=2)
                    c.request("GET", "/viewer-config.json")
                    c.getresponse().read()
                    c.close()
                except (OSError, http.client.HTTPException):
                    pass

        threads = [threading.Thread(target=hammer, daemon=True) for _ in range(4)]
        for t in threads:
            t.start()
        time.sleep(0.2)
        proc.send_signal(signal.SIGTERM)
        try:
            out, err = proc.communicate(timeout=10)
        finally:
            stop.set()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert out.strip().splitlines()[-1] == "dpges serve: stopped"
    assert "Traceback" not in err


def test_non_loopback_host_warns(run_dir, capsys, monkeypatch):
    # run_serve on 0.0.0.0, stopped at once by a serve_forever that returns: only the messages are checked
    monkeypatch.setattr(serve_mod.ViewerServer, "serve_forever", lambda self, poll_interval=0.5: None)
    assert run_serve(ServeConfig(model=run_dir, host="0.0.0.0", port=0, web_format=False)) == 0
    cap = capsys.readouterr()
    assert "reachable from the network" in cap.err and len(cap.err.strip().splitlines()) <= 2
    assert re.search(r"http://127\.0\.0\.1:\d+/", cap.out)
