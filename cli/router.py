"""`fedcdl router`: a Zenoh session in router mode for client-mode runs (clients connect to it).

One router per host; routers on several hosts mesh with ``--connect``. With ``--tls-*``
the router's ``tls/`` links (listening and connecting) use those certificates (mutual TLS).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

DEFAULT_ROUTER_LISTEN = ["tcp/127.0.0.1:7447"]


def tls_settings(root_ca: Path, certificate: Path, private_key: Path) -> list[tuple[str, str]]:
    """The Zenoh ``transport/link/tls`` keys for mutual TLS with one certificate both ways."""
    values = {"root_ca_certificate": root_ca, "listen_certificate": certificate,
              "listen_private_key": private_key, "connect_certificate": certificate,
              "connect_private_key": private_key}
    settings = [(f"transport/link/tls/{key}", json.dumps(str(Path(path).resolve()))) for key, path in values.items()]
    return settings + [("transport/link/tls/enable_mtls", "true")]


def router(listen: list[str] = typer.Option(DEFAULT_ROUTER_LISTEN, "--listen",
                                            help="endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)"),
           connect: list[str] = typer.Option([], "--connect",
                                             help="another host's router to mesh with, e.g. tcp/hostb:7447 "
                                                  "or tls/hostb:7448 (repeatable; retried until it is up) [default: none]"),
           tls_root_ca: Optional[Path] = typer.Option(None, help="CA certificate (PEM) that signed the routers' "
                                                                 "certificates; enables mutual TLS on tls/ links [default: none, no TLS]"),
           tls_cert: Optional[Path] = typer.Option(None, help="this router's certificate (PEM) for tls/ links [default: none]"),
           tls_key: Optional[Path] = typer.Option(None, help="this router's private key (PEM) for tls/ links [default: none]"),
           ) -> None:
    """Run a Zenoh router until SIGINT/SIGTERM; the session is closed on the way out."""
    from fedcdl.proto.zenoh_bus import run_router

    extra: list[tuple[str, str]] = []
    tls = (tls_root_ca, tls_cert, tls_key)
    if any(tls):
        if not all(tls):
            raise typer.BadParameter("give all three of --tls-root-ca, --tls-cert and --tls-key")
        for path in tls:
            if not Path(path).is_file():
                raise typer.BadParameter(f"{path}: no such file")
        extra = tls_settings(*tls)
    elif any(e.startswith("tls/") for e in (*listen, *connect)):
        raise typer.BadParameter("tls/ endpoints need --tls-root-ca, --tls-cert and --tls-key")
    mesh = f"; meshing with {', '.join(connect)}" if connect else ""
    typer.echo(f"zenoh router listening on {', '.join(listen)}{mesh}", err=True)
    run_router(list(listen), connect=list(connect), extra=extra)
