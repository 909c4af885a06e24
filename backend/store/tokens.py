"""API tokens with roles, stored hashed.

A token is `dxs_` + 43 URL-safe characters (256 random bits). Only its SHA-256 is stored: a
leaked database does not leak usable tokens, and with that much entropy a slow KDF adds
nothing. Roles are ordered: demonstrator < researcher < admin.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from typing import Any

from backend.store.db import Database, NotFound, StoreError

ROLES = ("demonstrator", "researcher", "admin")
TOKEN_PREFIX = "dxs_"


def role_rank(role: str) -> int:
    return ROLES.index(role)


def hash_token(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


class TokenError(StoreError, ValueError):
    """A bad token request (unknown role, bad name)."""


@dataclass
class TokenRecord:
    id: int
    name: str
    role: str
    prefix: str
    created_at: str
    last_used_at: str | None
    revoked_at: str | None
    auto: bool

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


class TokenRepository:
    def __init__(self, database: Database) -> None:
        self.database = database

    def create(self, name: str, role: str, *, auto: bool = False) -> tuple[str, TokenRecord]:
        """A new token; the plain token is returned once and never stored."""
        if role not in ROLES:
            raise TokenError(f"unknown role {role!r}; expected one of {', '.join(ROLES)}")
        if not name or len(name) > 100:
            raise TokenError("token name must be 1-100 characters")
        token = TOKEN_PREFIX + secrets.token_urlsafe(32)
        with self.database.write() as db:
            cursor = db.conn.execute(
                "INSERT INTO tokens (name, role, token_hash, prefix, created_at, auto) "
                "VALUES (?, ?, ?, ?, ?, ?)",
                [name, role, hash_token(token), token[:10], _now(), int(auto)])
            token_id = int(cursor.lastrowid)
        return token, self.get(token_id)

    def get(self, token_id: int) -> TokenRecord:
        rows = self.database.rows(
            "SELECT id, name, role, prefix, created_at, last_used_at, revoked_at, auto "
            "FROM tokens WHERE id = ?", [token_id])
        if not rows:
            raise NotFound(f"token {token_id} does not exist")
        row = rows[0]
        return TokenRecord(**{**row, "auto": bool(row["auto"])})

    def list(self, include_revoked: bool = False) -> list[TokenRecord]:
        sql = ("SELECT id, name, role, prefix, created_at, last_used_at, revoked_at, auto "
               "FROM tokens")
        if not include_revoked:
            sql += " WHERE revoked_at IS NULL"
        return [TokenRecord(**{**r, "auto": bool(r["auto"])})
                for r in self.database.rows(sql + " ORDER BY id")]

    def revoke(self, token_id: int) -> TokenRecord:
        with self.database.write() as db:
            record = self.get(token_id)
            if record.revoked_at is None:
                db.conn.execute("UPDATE tokens SET revoked_at = ? WHERE id = ?", [_now(), token_id])
        return self.get(token_id)

    def revoke_auto(self) -> int:
        """Revoke the login-link tokens of earlier `serve` starts."""
        with self.database.write() as db:
            return db.conn.execute("UPDATE tokens SET revoked_at = ? WHERE auto = 1 AND "
                                   "revoked_at IS NULL", [_now()]).rowcount

    def authenticate(self, token: str) -> TokenRecord | None:
        """The live token record for a presented token, or None."""
        if not token or not token.startswith(TOKEN_PREFIX) or len(token) > 200:
            return None
        digest = hash_token(token)
        rows = self.database.rows(
            "SELECT id, name, role, prefix, created_at, last_used_at, revoked_at, auto, "
            "token_hash FROM tokens WHERE token_hash = ?", [digest])
        if not rows or rows[0]["revoked_at"] is not None:
            return None
        row = rows[0]
        if not hmac.compare_digest(row.pop("token_hash"), digest):
            return None
        return TokenRecord(**{**row, "auto": bool(row["auto"])})

    def touch(self, token_id: int) -> None:
        """Record use (at most a write per minute per token: see the auth layer). Best effort:
        it waits at most 50 ms for the write lock, so a long writer elsewhere never stalls
        the request that carries the token (StoreError if the lock is not free)."""
        with self.database.write(retries=0, busy_timeout_s=0.05) as db:
            db.conn.execute("UPDATE tokens SET last_used_at = ? WHERE id = ?", [_now(), token_id])
