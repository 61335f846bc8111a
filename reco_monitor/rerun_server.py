"""A local Rerun server (gRPC proxy plus web viewer) that listens on loopback unless told otherwise.

Rerun's Python ``serve_grpc`` / ``serve_web_viewer`` take no bind address and listen on every interface, which
would make a replay's camera images readable from the whole network. Rerun's own CLI takes ``--bind``: the
server runs as that process (``rerun --serve-web --bind ADDRESS``), a replay connects to it as to any viewer,
and the server outlives the replay, so a browser opened after the replay ended still gets the data (the server
buffers it, up to ``memory_limit``).
"""

from __future__ import annotations

import ipaddress
import os
import signal
import socket
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import quote

from reco_monitor.rerun_log import find_viewer_binary

__all__ = ["LOOPBACK", "RerunServer", "RerunServerConfig", "RerunServerError", "is_loopback"]

#: Where a served viewer listens unless the user asks otherwise.
LOOPBACK = "127.0.0.1"


class RerunServerError(RuntimeError):
    """The server could not be started; the message says why."""


def is_loopback(address: str) -> bool:
    """True for an address only this machine can reach (``127.0.0.0/8``, ``::1``, ``localhost``)."""
    if address == "localhost":
        return True
    try:
        return ipaddress.ip_address(address).is_loopback
    except ValueError:
        return False


@dataclass
class RerunServerConfig:
    """bind: the address both ports listen on (``0.0.0.0`` / ``::`` expose them to the network). Ports 0: free
    ones picked here. memory_limit: what the server buffers for late viewers (Rerun's syntax, ``2GB`` or
    ``25%``). inputs: files the server loads and serves before any stream arrives (e.g. an .rrd)."""

    bind: str = LOOPBACK
    grpc_port: int = 9876
    web_port: int = 9090
    memory_limit: str = "25%"
    start_timeout_s: float = 30.0
    executable_path: str | None = None
    inputs: tuple[str, ...] = ()


def _bundled_binary() -> str | None:
    """The viewer binary inside rerun-sdk's wheel (the ``rerun`` script runs it as a child process)."""
    try:
        import rerun_cli
    except ImportError:
        return None
    exe = Path(rerun_cli.__file__).parent / ("rerun.exe" if os.name == "nt" else "rerun")
    return str(exe) if exe.is_file() and os.access(exe, os.X_OK) else None


def _free_port(bind: str) -> int:
    family = socket.AF_INET6 if ":" in bind else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.bind((bind, 0))
        return int(s.getsockname()[1])


def _listening(host: str, port: int) -> bool:
    try:
        with socket.create_connection((host, port), timeout=0.2):
            return True
    except OSError:
        return False


@dataclass
class RerunServer:
    """``rerun --serve-web`` as a child process; use as a context manager (``stop`` on exit)."""

    config: RerunServerConfig = field(default_factory=RerunServerConfig)
    process: subprocess.Popen | None = None
    _stderr: object = field(default=None, repr=False)

    @property
    def _connect_host(self) -> str:
        # a wildcard bind is reached through loopback from this machine
        return LOOPBACK if self.config.bind in ("0.0.0.0", "::", "") else self.config.bind

    @property
    def grpc_url(self) -> str:
        """What a recording stream connects to (``RerunSink("connect", url=...)``)."""
        host = self._connect_host
        host = f"[{host}]" if ":" in host else host
        return f"rerun+http://{host}:{self.config.grpc_port}/proxy"

    @property
    def viewer_url(self) -> str:
        """The page to open in a browser."""
        host = self._connect_host
        host = f"[{host}]" if ":" in host else host
        return f"http://{host}:{self.config.web_port}/?url={quote(self.grpc_url, safe='')}"

    def start(self) -> "RerunServer":
        cfg = self.config
        exe = cfg.executable_path or _bundled_binary() or find_viewer_binary()
        if exe is None:
            raise RerunServerError("no rerun binary found (it ships with rerun-sdk)")
        if cfg.grpc_port == 0:
            cfg.grpc_port = _free_port(cfg.bind or "0.0.0.0")
        if cfg.web_port == 0:
            cfg.web_port = _free_port(cfg.bind or "0.0.0.0")
        for port in (cfg.grpc_port, cfg.web_port):
            if _listening(self._connect_host, port):
                raise RerunServerError(f"port {port} on {self._connect_host} is already in use")
        args = [exe, "--serve-web", "--bind", cfg.bind, "--port", str(cfg.grpc_port),
                "--web-viewer-port", str(cfg.web_port), "--server-memory-limit", cfg.memory_limit, *map(str, cfg.inputs)]
        self._stderr = tempfile.TemporaryFile()  # a file, not a pipe: nobody reads it while the server runs
        # its own process group: the ``rerun`` script on PATH runs the real binary as a child, and stop() must
        # end both
        self.process = subprocess.Popen(args, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=self._stderr,
                                        start_new_session=True)
        deadline = time.monotonic() + cfg.start_timeout_s
        while not (_listening(self._connect_host, cfg.grpc_port) and _listening(self._connect_host, cfg.web_port)):
            if self.process.poll() is not None:
                self._stderr.seek(0)
                err = self._stderr.read().decode("utf-8", "replace").strip().splitlines()
                raise RerunServerError(f"rerun --serve-web exited ({err[-1] if err else 'no message'})")
            if time.monotonic() > deadline:
                self.stop()
                raise RerunServerError(f"rerun --serve-web did not listen within {cfg.start_timeout_s:g} s")
            time.sleep(0.1)
        return self

    def running(self) -> bool:
        return self.process is not None and self.process.poll() is None

    def wait(self) -> None:
        """Block until the server process ends (the caller interrupts it with Ctrl-C)."""
        if self.process is not None:
            self.process.wait()

    def stop(self) -> None:
        if self.process is None:
            return
        group = self.process.pid
        for sig in (signal.SIGTERM, signal.SIGKILL):
            try:
                os.killpg(group, sig)
            except ProcessLookupError:
                break
            try:
                self.process.wait(timeout=10)
                break
            except subprocess.TimeoutExpired:
                continue
        self._stderr.close()
        self.process = None

    def __enter__(self) -> "RerunServer":
        return self.start() if self.process is None else self

    def __exit__(self, *exc) -> None:
        self.stop()
