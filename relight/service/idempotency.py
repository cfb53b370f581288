"""Idempotency keys: the row an earlier request with the same key created.

A client that retries a request with the same ``Idempotency-Key`` gets the job or render the
first request created; reusing a key for a different request is a 409. Jobs are scoped by
tenant, renders by their job.
"""

from __future__ import annotations

from typing import TypeVar

from sqlalchemy import select

from relight.service.errors import ApiError

Row = TypeVar("Row")


def replayed(
    state, model: type[Row], scope: dict, key: str | None, request_sha: str, noun: str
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
