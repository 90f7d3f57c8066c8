"""Container entry point: ``python -m services.lab.entry ARGS...`` == ``swingsafe ARGS...``.

If ``SWINGSAFE_LAB_SECRET`` is unset and ``SWINGSAFE_LAB_SECRET_FILE`` names a file
(the ``lab-secret`` written by ``services.lab.provision``), the secret is read from
it first, so the secret never appears in the compose file or ``docker inspect``.
"""
from __future__ import annotations

import os
import sys

FILE_ENVS = {"SWINGSAFE_LAB_SECRET": "SWINGSAFE_LAB_SECRET_FILE"}


def load_file_envs(env: dict) -> dict:
    env = dict(env)
    for var, file_var in FILE_ENVS.items():
        path = env.get(file_var)
        if not env.get(var) and path:
            try:
                with open(path) as f:
                    env[var] = f.read().strip()
            except OSError as e:
                print(f"swingsafe: cannot read {file_var}={path}: {e.strerror}", file=sys.stderr)
                raise SystemExit(2) from None
    return env


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    os.environ.update(load_file_envs(dict(os.environ)))
    from services.cli import main as cli_main

    return cli_main(argv)


if __name__ == "__main__":
    sys.exit(main())
