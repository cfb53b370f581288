"""Webhooks: a per-job URL told when the job (or one of its renders) finishes.

Deliveries go through an outbox table: :func:`enqueue` inserts a row in the same
transaction as the state change it reports, so an event is never lost to a crash between
"job finished" and "webhook sent"; :class:`Deliverer` POSTs due rows, retrying with
exponential back-off (with jitter) until a 2xx or ``webhook_max_attempts``. Delivery is at
least once: receivers deduplicate on ``X-Relight-Delivery``.

Each request is signed like Stripe's: ``X-Relight-Signature: t=<unix time>,v1=<hex>`` where
``hex = HMAC-SHA256(secret, "<t>." + body)``; :func:`verify_signature` is the check a
receiver runs (with a tolerance on ``t`` against replays).
"""

from __future__ import annotations

import datetime as dt
import hashlib
import hmac
import ipaddress
import json
import logging
import random
import socket
import threading
import time
import uuid
from typing import Any
from urllib.parse import urlsplit

import httpx
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from relight.service.db import Database, WebhookDelivery, utcnow
from relight.service.settings import Settings

log = logging.getLogger(__name__)

SIGNATURE_HEADER = "X-Relight-Signature"


class WebhookUrlError(ValueError):
    """A webhook URL the service will not call."""


def check_url(url: str, allow_private: bool) -> None:
    """Refuse non-HTTP URLs and, unless allowed, hosts on loopback/private networks (SSRF)."""
    parts = urlsplit(url)
    if parts.scheme not in ("http", "https") or not parts.hostname:
        raise WebhookUrlError("webhook_url must be an http(s) URL with a host")
    if parts.username or parts.password:
        raise WebhookUrlError("webhook_url must not contain credentials")
    if allow_private:
        return
    try:
        infos = socket.getaddrinfo(parts.hostname, parts.port or 443, type=socket.SOCK_STREAM)
    except (socket.gaierror, UnicodeError) as exc:
        raise WebhookUrlError(f"webhook_url host {parts.hostname!r} does not resolve") from exc
    for info in infos:
        address = ipaddress.ip_address(info[4][0])
        if not address.is_global:
            raise WebhookUrlError(f"webhook_url host resolves to a non-public address {address}")


def sign(secret: str, body: bytes, timestamp: int | None = None) -> str:
    t = int(time.time()) if timestamp is None else timestamp
    mac = hmac.new(secret.encode(), f"{t}.".encode() + body, hashlib.sha256).hexdigest()
    return f"t={t},v1={mac}"


def verify_signature(secret: str, header: str, body: bytes, tolerance_s: float = 300) -> bool:
    """True when ``header`` is a valid signature of ``body`` made within ``tolerance_s``."""
    try:
        fields = dict(item.split("=", 1) for item in header.split(","))
        t = int(fields["t"])
    except (ValueError, KeyError):
        return False
    if abs(time.time() - t) > tolerance_s:
        return False
    expected = sign(secret, body, t).split("v1=", 1)[1]
    return hmac.compare_digest(expected, fields.get("v1", ""))


def enqueue(
    session: Session, job_id: str, url: str | None, secret: str | None, event: str, data: Any
) -> None:
    """Add a delivery to the outbox (inside the caller's transaction)."""
    if not url or not secret:
        return
    delivery_id = str(uuid.uuid4())
    payload = json.dumps(
        {"id": delivery_id, "event": event, "created_at": utcnow().isoformat(), "data": data},
        default=str,
    )
    session.add(
        WebhookDelivery(
            id=delivery_id, job_id=job_id, event=event, url=url, secret=secret, payload=payload
        )
    )


def backoff_seconds(attempt: int, base: float, cap: float, rng: random.Random) -> float:
    """Delay before retry number ``attempt`` (1, 2, ...): base * 2^(attempt-1), capped,
    times a jitter in [0.8, 1.2]."""
    return min(base * 2.0 ** (attempt - 1), cap) * rng.uniform(0.8, 1.2)


class Deliverer:
    """A thread that sends due outbox rows."""

    LEASE = dt.timedelta(seconds=60)

    def __init__(self, settings: Settings, db: Database) -> None:
        self.settings = settings
        self.db = db
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._rng = random.Random()
        self._thread = threading.Thread(target=self._loop, name="relight-webhooks", daemon=True)
        self._client = httpx.Client(
            timeout=settings.webhook_timeout_seconds, follow_redirects=False
        )

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=10)
        self._client.close()

    def wake(self) -> None:
        self._wake.set()

    def _claim(self) -> list[WebhookDelivery]:
        """Due rows, leased to this thread (a crash mid-send retries after the lease)."""
        now = utcnow()
        with self.db.session() as session:
            rows = (
                session.execute(
                    select(WebhookDelivery)
                    .where(WebhookDelivery.state == "pending")
                    .where(WebhookDelivery.next_attempt_at <= now)
                    .order_by(WebhookDelivery.next_attempt_at)
                    .limit(20)
                    .with_for_update(skip_locked=True)
                )
                .scalars()
                .all()
            )
            for row in rows:
                row.next_attempt_at = now + self.LEASE
            return list(rows)

    def _send(self, row: WebhookDelivery) -> str | None:
        """None on success, else what went wrong."""
        body = row.payload.encode()
        try:
            if not self.settings.webhook_allow_private:
                check_url(row.url, allow_private=False)
            response = self._client.post(
                row.url,
                content=body,
                headers={
                    "Content-Type": "application/json",
                    SIGNATURE_HEADER: sign(row.secret, body),
                    "X-Relight-Event": row.event,
                    "X-Relight-Delivery": row.id,
                    "User-Agent": "relight-webhooks/1",
                },
            )
        except (httpx.HTTPError, WebhookUrlError) as exc:
            return f"{type(exc).__name__}: {exc}"[:500]
        if 200 <= response.status_code < 300:
            return None
        return f"HTTP {response.status_code}"

    def deliver_due(self) -> int:
        """Send every due delivery once; returns how many were sent successfully."""
        sent = 0
        for row in self._claim():
            error = self._send(row)
            with self.db.session() as session:
                current = session.get(WebhookDelivery, row.id)
                if current is None:
                    continue
                current.attempts += 1
                if error is None:
                    current.state = "delivered"
                    current.delivered_at = utcnow()
                    current.last_error = None
                    sent += 1
                else:
                    current.last_error = error
                    if current.attempts >= self.settings.webhook_max_attempts:
                        current.state = "failed"
                    else:
                        delay = backoff_seconds(
                            current.attempts,
                            self.settings.webhook_backoff_seconds,
                            self.settings.webhook_max_backoff_seconds,
                            self._rng,
                        )
                        current.next_attempt_at = utcnow() + dt.timedelta(seconds=delay)
        return sent

    def _next_due_in(self) -> float:
        """Seconds until the earliest pending delivery is due (at most 1)."""
        with self.db.reader() as session:
            due = session.execute(
                select(func.min(WebhookDelivery.next_attempt_at)).where(
                    WebhookDelivery.state == "pending"
                )
            ).scalar()
        if due is None:
            return 1.0
        if due.tzinfo is None:
            due = due.replace(tzinfo=dt.UTC)
        return min(max((due - utcnow()).total_seconds(), 0.02), 1.0)

    def _loop(self) -> None:
        while not self._stop.is_set():
            wait = 1.0
            try:
                self.deliver_due()
                wait = self._next_due_in()
            except Exception:  # keep delivering after a database hiccup
                log.exception("webhook delivery round failed")
            self._wake.wait(timeout=wait)
            self._wake.clear()
