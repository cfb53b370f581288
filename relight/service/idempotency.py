"""Idempotency keys: the row an earlier request with the same key created.

A client that retries a request with the same ``Idempotency-Key`` gets the job or render the
first request created; reusing a key for a different request is a 409. Jobs are scoped by
tenant, renders by their job.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any, TypeVar

from sqlalchemy import select
from sqlalchemy.exc import IntegrityError

from relight.service.db import Job, Render
from relight.service.errors import ApiError

if TYPE_CHECKING:
    from relight.service.deps import ServiceState

Row = TypeVar("Row", Job, Render)


def replayed(
    state: ServiceState,
    model: type[Row],
    scope: dict[str, Any],
    key: str | None,
    request_sha: str | None,
    noun: str,
) -> Row | None:
    """The ``model`` row with ``idempotency_key == key`` and the ``scope`` columns' values.

    Parameters
    ----------
    state : ServiceState (its database)
    model : the table's ORM class (``Job`` or ``Render``), with ``idempotency_key``,
        ``request_sha256`` and ``id`` columns
    scope : column name -> value that a replay must share (the tenant, the job)
    key : the request's Idempotency-Key, or None (no replay)
    request_sha : the request's fingerprint
    noun : what a row is ("job", "render"), for the 409's message

    Raises
    ------
    ApiError
        409 when the key was used by a request with another fingerprint.
    """
    if key is None:
        return None
    clauses = [getattr(model, column) == value for column, value in scope.items()]
    with state.db.reader() as session:
        row = session.execute(
            select(model).where(*clauses, model.idempotency_key == key)
        ).scalar_one_or_none()
    if row is None:
        return None
    if row.request_sha256 != request_sha:
        raise ApiError(
            409,
            f"Idempotency-Key already used for a different {noun} request",
            [("Idempotency-Key", f"used by {noun} {row.id}")],
        )
    return row


def insert_or_replay(
    state: ServiceState,
    row: Row,
    scope: dict[str, Any],
    noun: str,
    undo: Callable[[], None],
) -> tuple[str, bool]:
    """Commit a new ``row`` and wake the runner; returns (its id, False). When a concurrent
    request with the same idempotency key committed first (the unique constraint fails),
    ``undo`` removes what this request prepared and the winner's id is returned, True."""
    try:
        with state.db.session() as session:
            session.add(row)
    except IntegrityError:
        undo()
        replay = replayed(state, type(row), scope, row.idempotency_key, row.request_sha256, noun)
        if replay is None:
            raise
        return replay.id, True
    state.notify()
    return row.id, False
