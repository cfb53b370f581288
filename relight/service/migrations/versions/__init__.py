"""The migration scripts, one per revision (Alembic loads them by file, not by import)."""
