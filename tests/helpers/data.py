"""Test databases the API, security and client tests share: the public DAPG door human demos
imported as a user would, and one token per role (real tokens through the store)."""

from __future__ import annotations

from pathlib import Path

from backend.store import Store
from backend.store.transfer import import_demos
from tests.conftest import DOOR_DEMOS, require_shared

ROLES = ("demonstrator", "researcher", "admin")


def door_database(db: Path, *, keep: int | None = None, demonstrator: str | None = None,
                  tags: tuple[str, ...] = ()) -> Store:
    """A store at `db` with the 25 door demos (only the first `keep` if given)."""
    store = Store.open(db)
    import_demos(store, require_shared(DOOR_DEMOS).read_bytes(), "dapg", "door",
                 demonstrator=demonstrator, tags=list(tags))
    if keep is not None:
        for demo_id in range(keep + 1, store.demos.count() + 1):
            store.demos.delete(demo_id)
    return store


def role_tokens(store: Store, roles: tuple[str, ...] = ROLES) -> dict[str, str]:
    """A token named t-<role> per role."""
    return {role: store.tokens.create(f"t-{role}", role)[0] for role in roles}
