"""The job store's Alembic migrations (SQLite and PostgreSQL), shipped inside the package so
an installed wheel finds them: ``env.py``, ``script.py.mako`` and ``versions/``.
:func:`relight.service.db.alembic_config` points Alembic here; nothing imports these modules."""
