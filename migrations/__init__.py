"""Alembic migrations of the bldgctl database, shipped as a package.

Service code runs them programmatically (``service.db.migrate``) with ``script_location``
pointing at this package, so no alembic.ini is needed in the working directory.
"""
