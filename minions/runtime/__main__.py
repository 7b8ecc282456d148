"""`python -m minions.runtime`: serve one function until told to stop, idle or too old."""

from __future__ import annotations

import argparse
import logging
import os
import sys

from minions.errors import ConfigError
from minions.runtime.server import serve
from minions.runtime.settings import SECRET_VARIABLES, RuntimeSettings, read_secrets


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m minions.runtime", description=__doc__)
    parser.add_argument("--instance-id", default="", help="names this process for `minions gc`")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        settings = RuntimeSettings.from_env({**os.environ, **read_secrets(os.environ)})
    except ConfigError as exc:
        print(f"minions runtime: {exc}", file=sys.stderr)
        return 2
    finally:
        for name in SECRET_VARIABLES:
            os.environ.pop(name, None)
    if args.instance_id and not settings.instance_id:
        settings = RuntimeSettings(**{**settings.__dict__, "instance_id": args.instance_id})
    reason = serve(settings)
    logging.getLogger("minions.runtime").info("exited: %s", reason)
    logging.shutdown()
    return 0


if __name__ == "__main__":
    code = main()
    sys.stdout.flush()
    sys.stderr.flush()
    # The server has stopped and nothing is buffered: skip the interpreter's
    # teardown of torch and gRPC (0.3 s a process), which only delays the stop.
    os._exit(code)
