"""``python -m hrc_torchrl.serve checkpoint=<run> [scheduler=rl] [port=8000] [host=127.0.0.1]
[journal=outputs/live/journal] [<Hydra overrides>...]``: the live scheduling service
(:mod:`hrc_torchrl.live.app`, docs/live.md).

The problem is composed from ``conf/evaluate.yaml`` with the remaining ``key=value`` overrides
(``scenario=...``, ``assembly=...``, ``scheduler.dispatch.rule=...``), as evaluation does. The
service binds 127.0.0.1 unless ``host`` says otherwise; any other address needs a bearer token
of at least 16 characters in the environment variable ``HRC_TORCHRL_API_TOKEN`` (it refuses to
start without one). On start it replays every journal in ``journal`` and resumes those sessions.
Exit status 2 with one ``error:`` line on bad input.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Mapping, Sequence

TOKEN_ENV = "HRC_TORCHRL_API_TOKEN"
LOOPBACK = ("127.0.0.1", "localhost", "::1")
KEYS = {"checkpoint": None, "scheduler": None, "port": "8000", "host": "127.0.0.1",
        "journal": "outputs/live/journal", "fsync": "true"}


def parse(argv: Sequence[str]) -> tuple[dict[str, str | None], list[str]]:
    """Split ``argv`` into the service keys (:data:`KEYS`) and the Hydra overrides."""
    from hrc_torchrl.config import split_cli_args

    return split_cli_args(argv, KEYS)


def build(argv: Sequence[str], env: Mapping[str, str] | None = None):
    """``(app, host, port, service)`` for the command line ``argv`` (``env``: the environment the
    token is read from; default ``os.environ``); :class:`ConfigError` on bad input."""
    from hrc_torchrl.config import compose_config
    from hrc_torchrl.errors import ConfigError, check_choice, check_int
    from hrc_torchrl.live.app import create_app
    from hrc_torchrl.live.session import LiveService

    opts, overrides = parse(argv)
    port = check_int("port", int(opts["port"]) if opts["port"].isdigit() else opts["port"],
                     minimum=1, maximum=65535)
    host = opts["host"]
    token = (os.environ if env is None else env).get(TOKEN_ENV) or None
    if host not in LOOPBACK and token is None:
        raise ConfigError(f"host={host}: binding beyond the loopback interface needs an API token; "
                          f"set {TOKEN_ENV} (at least 16 characters)")
    if token is not None and len(token) < 16:
        raise ConfigError(f"{TOKEN_ENV}: expected at least 16 characters, got {len(token)}")
    fsync = check_choice("fsync", opts["fsync"], ("true", "false")) == "true"
    scheduler = opts["scheduler"] or ("rl" if opts["checkpoint"] else "dispatch")
    cfg = compose_config(overrides, config_name="evaluate")
    journal = opts["journal"] or None
    service = LiveService(cfg, scheduler=scheduler, checkpoint=opts["checkpoint"] or None,
                          journal=journal, fsync=fsync)
    return create_app(service, token=token), host, port, service


def main(argv: Sequence[str] | None = None) -> int:
    import torch
    import uvicorn
    from hydra.errors import HydraException

    from hrc_torchrl.errors import AssemblyError, ConfigError
    from hrc_torchrl.live.session import JournalError

    torch.set_num_threads(1)
    try:
        app, host, port, service = build(list(sys.argv[1:] if argv is None else argv))
    except (ConfigError, AssemblyError, JournalError, HydraException) as exc:
        print(f"error: {str(exc).splitlines()[0]}", file=sys.stderr)
        return 2
    print(f"hrc_torchrl live: scheduler {service.default}, scenario {service.problem.scenario}, "
          f"{len(service.ids())} sessions resumed; http://{host}:{port}/ (API docs at /docs)",
          flush=True)
    uvicorn.run(app, host=host, port=port, log_level="warning")
    return 0


if __name__ == "__main__":
    sys.exit(main())
