"""Comfort floor: a building's ``min_indoor_c`` (default 16 °C).

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-18
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("buildings") as batch:
        batch.add_column(sa.Column("min_indoor_c", sa.Float(), nullable=False, server_default="16"))


def downgrade() -> None:
    with op.batch_alter_table("buildings") as batch:
        batch.drop_column("min_indoor_c")
