"""Where a recording goes: a ``.rrd`` file, a spawned desktop viewer, a web viewer on localhost."""
from __future__ import annotations

import os
import sys
import uuid

__all__ = ["rerun_sdk", "open_stream", "finish", "block", "viewer_command"]


def rerun_sdk():
    """The ``rerun`` module, or an ImportError saying how to install it."""
    try:
        import rerun as rr
        import rerun.blueprint  # noqa: F401
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError(
            "netalt.rerun_log needs the Rerun SDK: install it with `pip install rerun-sdk` "
            "(tested with rerun-sdk 0.41)") from exc
    return rr


def open_stream(rr, *, application_id, recording_id, path, spawn, web, blueprint, grpc_port, spawn_port, name):
    """A fresh ``RecordingStream`` with its sinks set; returns ``(rec, path, grpc_uri)``.

    With no output at all, writes ``<name>.rrd`` in the current folder.
    """
    rec = rr.RecordingStream(application_id, recording_id=recording_id or uuid.uuid4())
    sinks, uri = [], None
    if not (path or spawn or web):
        path = f"{name or 'netalt'}.rrd"
    if path:
        path = os.fspath(path)
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        sinks.append(rr.FileSink(path))
    if spawn:
        rr.spawn(port=spawn_port, connect=False, recording=rec)
        sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{spawn_port}/proxy"))
    if web:
        port = grpc_port if grpc_port is not None else (spawn_port + 1 if spawn else 9876)
        server = rr.GrpcServerSink("127.0.0.1", port)
        uri = server.uri
        sinks.append(server)
    rec.set_sinks(*sinks, default_blueprint=blueprint)
    return rec, path, uri


def block(rec):
    """Keep serving until Ctrl-C, then disconnect."""
    import time

    print("netalt: serving the recording; press Ctrl-C to stop", file=sys.stderr)
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        pass
    rec.disconnect()


def viewer_command() -> str:
    """The ``rerun`` executable of this environment (a venv's ``bin/rerun`` is often not on PATH)."""
    import shutil

    local = os.path.join(os.path.dirname(sys.executable), "rerun")
    if os.access(local, os.X_OK) and shutil.which("rerun") != local:
        return local
    return "rerun"


def finish(rr, rec, *, path, spawn, web, uri, web_port, open_browser, wait, quiet=False):
    """Flush; serve the web viewer if asked; close a file-only stream so the file is complete."""
    rec.flush()
    if web:
        rr.serve_web_viewer(web_port=web_port, open_browser=open_browser, connect_to=uri)
        if not quiet:
            print(f"netalt: Rerun web viewer on http://localhost:{web_port or 9090}/?url={uri}", file=sys.stderr)
    if path and not quiet:
        cmd = viewer_command()
        print(f"netalt: Rerun recording in {path} (open it with `{cmd} {path}`, "
              f"or `{cmd} --serve-web {path}` without a display)", file=sys.stderr)
    if web and wait:
        block(rec)
    elif not (web or spawn):
        rec.disconnect()  # only a file: write its footer now
