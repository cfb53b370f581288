"""Alembic environment: the URL comes from the caller (:func:`relight.service.db.migrate`,
through :func:`relight.service.db.alembic_config`), ``-x url=...``, or ``$RELIGHT_DATABASE``;
the target metadata is the service's models."""

from __future__ import annotations

import logging.config
import os

from alembic import context

from relight.service.db import Base, make_engine

config = context.config
if config.config_file_name and config.attributes.get("configure_logging", True):
    logging.config.fileConfig(config.config_file_name, disable_existing_loggers=False)


def _database_url() -> str:
    """The caller's URL, else ``-x url=...``, else ``$RELIGHT_DATABASE`` (psycopg 3 for
    ``postgresql://``)."""
    given = (
        config.attributes.get("url")
        or context.get_x_argument(as_dictionary=True).get("url")
        or os.environ.get("RELIGHT_DATABASE")
    )
    if not given:
        raise SystemExit("alembic: give the database with -x url=... or $RELIGHT_DATABASE")
    url = str(given)
    if url.startswith(("postgresql://", "postgres://")):
        url = "postgresql+psycopg://" + url.split("://", 1)[1]
    return url


url = _database_url()


def run_migrations_offline() -> None:
    context.configure(url=url, target_metadata=Base.metadata, literal_binds=True)
    with context.begin_transaction():
        context.run_migrations()


def run_migrations_online() -> None:
    engine = make_engine(url)
    try:
        with engine.connect() as connection:
            context.configure(
                connection=connection,
                target_metadata=Base.metadata,
                render_as_batch=connection.dialect.name == "sqlite",
            )
            with context.begin_transaction():
                if connection.dialect.name == "postgresql":
                    # several instances may start at once: one migrates, the others wait
                    connection.exec_driver_sql("SELECT pg_advisory_xact_lock(7254311)")
                context.run_migrations()
    finally:
        engine.dispose()


if context.is_offline_mode():
    run_migrations_offline()
else:
    run_migrations_online()
