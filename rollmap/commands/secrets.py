"""``rollmap secrets``: the fleet's Zenoh credentials and the API token, generated on this machine.

``rollmap secrets init --dir D --robots r1,r2`` creates what is missing and keeps what exists (safe
to run at every start): ``D/zenoh-users.txt`` for the router (``rollmap router --zenoh-users``),
``D/mapper.cred``, ``D/api.cred`` and ``D/robots/<id>.cred`` for the clients
(``--zenoh-credentials``), ``D/api-token`` for the API's state-changing endpoints. Every file is
0600 in a 0700 directory. ``rollmap secrets rotate --dir D`` replaces every password and the token
(or only ``--users``, each of which must already have credentials: rotate never adds a user, init
does); restart the router, then the services, for the new ones to take effect.
No secret is ever printed.
"""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("secrets", help="generate or rotate the fleet's credentials",
                                   description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    actions = parser.add_subparsers(dest="secrets_action", metavar="ACTION", required=True)
    init = actions.add_parser("init", help="create missing credentials, keep existing ones")
    init.add_argument("--dir", required=True, help="secrets directory (created 0700)")
    init.add_argument("--robots", default="", help="comma-separated robot ids to create credentials for")
    init.set_defaults(func=run)
    rotate = actions.add_parser("rotate", help="replace passwords and the API token")
    rotate.add_argument("--dir", required=True, help="secrets directory made by `rollmap secrets init`")
    rotate.add_argument("--users", default=None,
                        help="comma-separated users to rotate (mapper, api, robot.<id>); default: all, and the "
                        "API token")
    rotate.set_defaults(func=run)


def _split(text: str | None) -> list[str]:
    return [part.strip() for part in (text or "").split(",") if part.strip()]


def run(args: argparse.Namespace) -> int:
    import sys
    from pathlib import Path

    from schemas.keys import KeyExprError
    from services.security import CredentialsError, SecretsLayout, write_fleet_secrets

    root = Path(args.dir)
    try:
        if args.secrets_action == "init":
            report = write_fleet_secrets(root, _split(args.robots))
        else:
            layout = SecretsLayout(root)
            if not layout.users_file.exists():
                raise CredentialsError(f"{layout.users_file} does not exist: run `rollmap secrets init` first")
            users = _split(args.users) or sorted(layout.existing_users())
            report = write_fleet_secrets(root, [], rotate=users, rotate_api_token=args.users is None)
    except (CredentialsError, KeyExprError, OSError) as exc:
        print(f"rollmap secrets: {exc}", file=sys.stderr)
        return 2
    for what in ("created", "rotated", "kept"):
        if report[what]:
            print(f"{what}: {', '.join(report[what])}")
    print(f"router: --zenoh-users {SecretsLayout(root).users_file}")
    if report["rotated"]:
        print("restart the router, then every service, for the rotated credentials to take effect")
    return 0
