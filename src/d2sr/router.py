"""A Zenoh router run from Python (a Python session opened in router mode), with the access
control, credentials and TLS of its JSON5 config (see deploy/); `d2sr router` runs it."""

from __future__ import annotations

import json
import logging
import threading

import zenoh

from d2sr.core.config import TransportSettings
from d2sr.core.shutdown import stop_on_signals
from d2sr.core.transport import TransportError, zenoh_config

log = logging.getLogger("d2sr.router")


def run_router(cfg: TransportSettings, stop: threading.Event | None = None) -> int:
    """Run a router with the transport settings of `cfg` until `stop` is set or a signal comes;
    the exit status (1: it could not start, the reason logged)."""
    stop = stop or threading.Event()
    try:
        conf = zenoh_config(cfg)
        conf.insert_json5("mode", json.dumps("router"))
        session = zenoh.open(conf)
    except (TransportError, zenoh.ZError) as err:
        log.error("cannot start the router: %s", err)
        return 1
    listen = json.loads(conf.get_json("listen/endpoints"))
    if isinstance(listen, dict):
        listen = listen.get("router", listen)
    log.info("router ready: zid %s, listening on %s", session.zid(), listen)
    stop_on_signals(stop)
    stop.wait()
    session.close()
    log.info("router stopped")
    return 0
