"""``comply view RUN``: open a recording in the Rerun viewer, native or in a browser.

The web viewer is Rerun's own (``rerun --serve-web``): an HTTP server for the viewer's page
and a gRPC server that streams the recording to it, both bound to 127.0.0.1 only. To look at
it from another machine, forward the two ports (``ssh -L``) instead of binding wider. The web
viewer is served a compacted copy of the recording (:func:`optimize_rrd`), which it loads much
faster; the recording itself is left as written.
"""

from __future__ import annotations

import argparse
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from urllib.parse import quote

import rerun as rr
import rerun_cli

from common.errors import ComplyError, ConfigError
from common.transport import free_port
from services.recorder.readback import recording_files
from services.recorder.recording_id import resolve_recording

LOOPBACK = "127.0.0.1"


def rerun_binary() -> Path:
    """The ``rerun`` executable of the installed rerun-sdk (not the Python wrapper script).

    Started directly, it receives the signals sent to it (the wrapper does not forward them).
    """
    try:
        exe = Path(rerun_cli.__file__).resolve().parent / "rerun"
        if exe.is_file():
            return exe
    except ImportError:
        pass
    found = shutil.which("rerun")
    if found is None:
        raise ConfigError("the rerun executable was not found (pip install rerun-sdk)")
    return Path(found)


def wait_listening(
    port: int, proc: subprocess.Popen, timeout_s: float, what: str = "the rerun viewer server"
) -> None:
    """Wait until ``proc`` accepts TCP connections on loopback ``port``.

    Raises ComplyError naming ``what`` if the process exits first or does not listen within
    ``timeout_s`` [s].
    """
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            with socket.create_connection((LOOPBACK, port), timeout=0.2):
                return
        except OSError:
            pass
        if proc.poll() is not None:
            raise ComplyError(f"{what} exited with code {proc.returncode}")
        if time.monotonic() > deadline:
            raise ComplyError(f"{what} did not listen on port {port}")
        time.sleep(0.05)


def web_url(web_port: int, grpc_port: int) -> str:
    """The address that opens the web viewer on the recording served at ``grpc_port``."""
    proxy = quote(f"rerun+http://{LOOPBACK}:{grpc_port}/proxy", safe="")
    return f"http://{LOOPBACK}:{web_port}/?url={proxy}"


def optimize_rrd(src: Path, dst: Path, timeout_s: float = 120.0) -> Path:
    """Compact a recording's chunks into ``dst`` (``rerun rrd optimize``); returns ``dst``.

    src: an .rrd file or a segment folder (all its segments into one file).
    The recorder writes one small chunk per entity and flush; compacted into few large chunks
    (same rows and blueprint, fewer bytes) the web viewer loads it much faster. Raises
    ComplyError if rerun fails.
    """
    files = [str(f) for f in recording_files(src)]
    proc = subprocess.run(
        [str(rerun_binary()), "rrd", "optimize", *files, "-o", str(dst)],
        capture_output=True,
        text=True,
        timeout=timeout_s,
    )
    if proc.returncode != 0:
        raise ComplyError(f"rerun rrd optimize {src} failed: {proc.stderr.strip()[-500:]}")
    return dst


def serve_web(
    path: Path, web_port: int = 0, grpc_port: int = 0, timeout_s: float = 30.0, quiet: bool = True
) -> tuple[subprocess.Popen, str]:
    """Serve ``path`` in Rerun's web viewer on loopback; returns (server process, URL).

    web_port / grpc_port: 0 picks free ports. Stop the server with :func:`stop_server`.
    """
    web_port = web_port or free_port()
    grpc_port = grpc_port or free_port()
    cmd = [
        str(rerun_binary()),
        "--serve-web",
        "--bind",
        LOOPBACK,
        "--web-viewer-port",
        str(web_port),
        "--port",
        str(grpc_port),
        str(path),
    ]
    out = subprocess.DEVNULL if quiet else None
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=out, stderr=out)
    try:
        wait_listening(web_port, proc, timeout_s)
        wait_listening(grpc_port, proc, timeout_s)
    except ComplyError:
        stop_server(proc)
        raise
    return proc, web_url(web_port, grpc_port)


def stop_server(proc: subprocess.Popen, grace_s: float = 5.0) -> None:
    """SIGINT (what rerun's server and comply's processes stop on), then SIGKILL after
    ``grace_s`` [s]; waits for the process."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(grace_s)
        except subprocess.TimeoutExpired:
            proc.kill()
    proc.wait()


def spawn_viewer(port: int = 0) -> str:
    """Start a native Rerun viewer (its own process) and return its gRPC URL to stream to."""
    port = port or free_port()
    rr.spawn(port=port, connect=False, executable_path=str(rerun_binary()))
    return f"rerun+http://{LOOPBACK}:{port}/proxy"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``comply view``."""
    parser.add_argument("run", help="run name (runs/RUN/recording.rrd), run folder or .rrd file")
    parser.add_argument("--runs", default="runs", help="runs folder (default runs)")
    parser.add_argument(
        "--web", action="store_true", help="serve the web viewer on 127.0.0.1 and print its URL"
    )
    parser.add_argument("--web-port", type=int, default=0, help="HTTP port (default: a free one)")
    parser.add_argument("--grpc-port", type=int, default=0, help="gRPC port (default: a free one)")


def main(args: argparse.Namespace) -> int:
    """``comply view``."""
    try:
        path = resolve_recording(args.run, args.runs)
    except ComplyError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if not args.web:
        return subprocess.call([str(rerun_binary()), *map(str, recording_files(path))])
    with tempfile.TemporaryDirectory(prefix="comply-view-") as tmp:
        try:
            served = optimize_rrd(path, Path(tmp) / "recording.rrd")
            proc, url = serve_web(served, args.web_port, args.grpc_port, quiet=True)
        except ComplyError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        print(f"serving {path}\nopen {url}\n(Ctrl-C stops the server)", flush=True)
        try:
            return proc.wait()
        except KeyboardInterrupt:
            return 0
        finally:
            stop_server(proc)
