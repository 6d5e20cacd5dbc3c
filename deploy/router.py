"""The embedded Zenoh router: a Python session in router mode (zenohd is not on PyPI).

    python -m deploy.router --listen tcp/127.0.0.1:7447 [--config deploy/zenoh/router.json5]

With ``--config`` the router enforces that file's access control (the same file the
``eclipse/zenoh`` container uses); its listen endpoints and credentials path are overridden
so that it runs on this machine.
"""

from __future__ import annotations

import argparse
import json
import threading
from pathlib import Path

import zenoh

from shared.bus import router_config
from shared.log import setup_logging
from shared.service import exit_if_shutdown_hangs, stop_on_signals


def open_router(listen: list[str], config_file: str | None = None) -> zenoh.Session:
    config = router_config(listen, config_file)
    if config_file:
        credentials = Path(config_file).with_name("credentials.txt")
        config.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(credentials.resolve())))
    return zenoh.open(config)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--listen", action="append", default=None, help="endpoint, e.g. tcp/127.0.0.1:7447")
    parser.add_argument("--config", default=None, help="router JSON5 config with access control")
    args = parser.parse_args(argv)
    log = setup_logging("router")
    stop = threading.Event()
    stop_on_signals(stop, log)
    exit_if_shutdown_hangs(stop)
    listen = args.listen or ["tcp/127.0.0.1:7447"]
    session = open_router(listen, args.config)
    log.info("router listening", extra={"endpoints": ",".join(listen), "acl": bool(args.config)})
    try:
        stop.wait()
    finally:
        session.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
