"""API keys per tenant, stored hashed, sent in the ``X-API-Key`` header.

A generated key reads ``rlk_<id>_<secret>``: ``id`` finds the row, and the row holds only a
random salt and ``HMAC-SHA256(salt, key)``, compared in constant time. Keys given at
start-up (``RELIGHT_BOOTSTRAP_KEYS``, for tests and first use) may be any string of 16+
characters; their row id is derived from the key's SHA-256. A key never leaves this module
in clear except once, when :func:`create_key` returns it.
"""

from __future__ import annotations

import hashlib
import hmac
import re
import secrets
import threading
import time

from sqlalchemy import select
from sqlalchemy.orm import Session

from relight.service.db import ApiKey, Database, Tenant, utcnow

KEY_PATTERN = re.compile(r"^rlk_([0-9a-f]{12})_([A-Za-z0-9_-]{32,64})$")
TENANT_PATTERN = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")


class InvalidTenant(ValueError):
    """A tenant name that is not 1-64 letters, digits, '_', '.', '-'."""


def key_id(key: str) -> str:
    """The row id of a key (embedded in generated keys, derived for bootstrap keys)."""
    match = KEY_PATTERN.match(key)
    if match:
        return match.group(1)
    return "b" + hashlib.sha256(key.encode()).hexdigest()[:23]


def _digest(salt: str, key: str) -> str:
    return hmac.new(bytes.fromhex(salt), key.encode(), hashlib.sha256).hexdigest()


def _ensure_tenant(session: Session, tenant: str) -> None:
    if not TENANT_PATTERN.match(tenant):
        raise InvalidTenant(f"tenant {tenant!r}: use 1-64 letters, digits, '_', '.', '-'")
    if session.get(Tenant, tenant) is None:
        session.add(Tenant(id=tenant))
        session.flush()


def store_key(session: Session, tenant: str, key: str) -> None:
    """Store a key (hashed) for a tenant, creating the tenant if needed; idempotent."""
    _ensure_tenant(session, tenant)
    kid = key_id(key)
    row = session.get(ApiKey, kid)
    if row is not None:
        if row.tenant_id != tenant or not hmac.compare_digest(row.digest, _digest(row.salt, key)):
            raise InvalidTenant(f"key id {kid} already belongs to another key or tenant")
        return
    salt = secrets.token_hex(16)
    session.add(ApiKey(id=kid, tenant_id=tenant, salt=salt, digest=_digest(salt, key)))


def create_key(db: Database, tenant: str) -> str:
    """A new random key for ``tenant`` (created if needed); the only time it is seen."""
    key = f"rlk_{secrets.token_hex(6)}_{secrets.token_urlsafe(32)}"
    with db.session() as session:
        store_key(session, tenant, key)
    return key


def revoke_key(db: Database, key: str) -> bool:
    with db.session() as session:
        row = session.get(ApiKey, key_id(key))
        if row is None or row.revoked_at is not None:
            return False
        row.revoked_at = utcnow()
        return True


class KeyVerifier:
    """Checks keys against the database, remembering good ones for ``ttl`` seconds (so a
    revoked key stops working within ``ttl``)."""

    def __init__(self, db: Database, ttl: float = 10.0) -> None:
        self.db = db
        self.ttl = ttl
        self._cache: dict[str, tuple[str, float]] = {}
        self._lock = threading.Lock()

    def tenant_of(self, key: str) -> str | None:
        """The tenant a key belongs to, or None for an unknown or revoked key."""
        if not key or len(key) > 200:
            return None
        fingerprint = hashlib.sha256(key.encode()).hexdigest()
        now = time.monotonic()
        with self._lock:
            hit = self._cache.get(fingerprint)
        if hit is not None and hit[1] > now:
            return hit[0]
        with self.db.reader() as session:
            query = select(ApiKey).where(ApiKey.id == key_id(key))
            row = session.execute(query).scalar_one_or_none()
            if row is None or row.revoked_at is not None:
                return None
            if not hmac.compare_digest(row.digest, _digest(row.salt, key)):
                return None
            tenant = row.tenant_id
        with self._lock:
            if len(self._cache) > 10_000:
                self._cache.clear()
            self._cache[fingerprint] = (tenant, now + self.ttl)
        return tenant
