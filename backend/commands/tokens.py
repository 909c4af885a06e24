"""`dexstudio tokens create|list|revoke`: API tokens with roles."""

from __future__ import annotations

import argparse
import json

from backend.commands import CommandError, settings_from
from backend.store import NotFound, Store
from backend.store.tokens import ROLES, TokenError


def register(subparsers: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    tokens = subparsers.add_parser("tokens", help="manage API tokens")
    sub = tokens.add_subparsers(dest="tokens_command", metavar="ACTION", required=True)
    p = sub.add_parser("create", parents=[common], help="create a token (printed once)")
    p.add_argument("--role", choices=ROLES, required=True)
    p.add_argument("--name", required=True)
    p.set_defaults(func=cmd_create)
    p = sub.add_parser("list", parents=[common], help="list live tokens")
    p.add_argument("--all", action="store_true", help="include revoked tokens")
    p.set_defaults(func=cmd_list)
    p = sub.add_parser("revoke", parents=[common], help="revoke a token by id")
    p.add_argument("id", type=int)
    p.set_defaults(func=cmd_revoke)


def cmd_create(args: argparse.Namespace) -> int:
    store = Store.open(settings_from(args).db)
    try:
        token, record = store.tokens.create(args.name, args.role)
    except TokenError as exc:
        raise CommandError(str(exc)) from exc
    print(f"created {record.role} token {record.id} for {record.name!r}; it is shown only once:")
    print(json.dumps({"id": record.id, "name": record.name, "role": record.role, "token": token}))
    return 0


def cmd_list(args: argparse.Namespace) -> int:
    store = Store.open(settings_from(args).db)
    for t in store.tokens.list(include_revoked=args.all):
        state = f"revoked {t.revoked_at}" if t.revoked_at else f"last used {t.last_used_at or '-'}"
        print(f"{t.id:>4}  {t.role:<13}{t.name:<24}{t.prefix}…  created {t.created_at}  {state}")
    return 0


def cmd_revoke(args: argparse.Namespace) -> int:
    store = Store.open(settings_from(args).db)
    try:
        record = store.tokens.revoke(args.id)
    except NotFound as exc:
        raise CommandError(str(exc)) from exc
    print(json.dumps({"id": record.id, "revoked_at": record.revoked_at}))
    return 0
