"""``swingsafe config``: print the configuration as TOML."""
from services.common.config import Config

HELP = "print the configuration in force as TOML (--defaults: every parameter with its default, unit and range)"


def add_arguments(p) -> None:
    p.add_argument("--defaults", action="store_true", help="print the defaults, ignoring --config/--set")


def run(args, cfg) -> int:
    print((Config() if args.defaults else cfg).to_toml(), end="")
    return 0
