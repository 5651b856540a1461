"""Run the server: FastAPI/uvicorn and the Viser scene in one process.

    python -m server [--host 127.0.0.1] [--api-port 8000] [--viser-port 8080] [--max-sessions 4]

Flags override INSACTOR_* environment variables, which override the defaults
(server/settings.py). Both ports are checked before anything is loaded, and the API socket
is held from then on, so a port that is taken fails at once with a clear message and a
non-zero exit code instead of after the models have compiled.
"""

from __future__ import annotations

import argparse
import errno
import socket
import sys

import uvicorn

from core.cpu_cores import parse_cores, pin_to_cores
from server.app import create_app
from server.settings import Settings

WS_MAX_MESSAGE_BYTES = 64 * 1024  # client messages are small; bigger ones close the socket


def parse_settings(argv: list[str] | None) -> Settings:
    parser = argparse.ArgumentParser(prog="python -m server", description=__doc__.split("\n")[0])
    parser.add_argument("--host", help="address to bind (default 127.0.0.1: this machine only)")
    parser.add_argument("--api-port", type=int, help="REST / websocket / pages (default 8000)")
    parser.add_argument("--viser-port", type=int, help="the 3D scene (default 8080)")
    parser.add_argument("--max-sessions", type=int,
                        help="live characters at once, websocket and Viser tabs (default 4)")
    parser.add_argument("--assist-force", type=float,
                        help="root assist: cap on a force holding the pelvis to the plan [N] "
                             "(default 0: off; not physical, docs/tracker.md)")
    parser.add_argument("--assist-torque", type=float,
                        help="root assist: cap on its torque [N m] (default 0)")
    parser.add_argument("--standing-plan-candidates", type=int,
                        help="POST /generate: plans sampled from standing to choose from "
                             "by simulating each (default 4; 1: no choice)")
    parser.add_argument("--continuation-plan-candidates", type=int,
                        help="POST /generate: the same where a plan continues the last "
                             "(default 1)")
    parser.add_argument("--live-plan-candidates", type=int,
                        help="live sessions: plans sampled from standing to choose from "
                             "(default 1: no choice; each more costs the character "
                             "about 0.6 s standing by)")
    parser.add_argument("--drift-replan", dest="drift_replan_m", type=float,
                        help="replan as soon as the body is this far from its plan on "
                             "average [m] (default 0: off)")
    parser.add_argument("--cpu-cores",
                        help="CPU cores to compute on, as taskset -c names them (e.g. 0; "
                             "default: all)")
    args = parser.parse_args(argv)
    overrides = {k: v for k, v in vars(args).items() if v is not None}
    return Settings(**overrides)


def bind(host: str, port: int, what: str) -> socket.socket:
    """A listening-ready TCP socket on host:port; SystemExit naming the port if it is taken."""
    sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as error:
        sock.close()
        reason = "is in use" if error.errno == errno.EADDRINUSE else f"cannot be bound ({error})"
        raise SystemExit(f"error: {what} port {port} on {host} {reason}; stop the other "
                         f"server or choose another port with --{what.lower()}-port") from None
    return sock


def main(argv: list[str] | None = None) -> int:
    settings = parse_settings(argv)
    # Before anything starts JAX: XLA sizes its thread pool once, from these cores.
    pin_to_cores(parse_cores(settings.cpu_cores))
    api_socket = bind(settings.host, settings.api_port, "API")
    if settings.viser:
        bind(settings.host, settings.viser_port, "Viser").close()  # Viser binds it itself
    app = create_app(settings, report=lambda line: print(line, flush=True))
    config = uvicorn.Config(app, ws="websockets-sansio", ws_max_size=WS_MAX_MESSAGE_BYTES,
                            lifespan="on", log_level="info")
    server = uvicorn.Server(config)
    server.run(sockets=[api_socket])
    if not server.started:
        print("error: the server did not start (see the messages above)", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
