"""Per-building state of the hourly cycle: learning watermark and calibration flag.

Revision ID: 0002
Revises: 0001
Create Date: 2024-01-02
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("buildings") as batch:
        batch.add_column(sa.Column("learned_until_ts", sa.BigInteger(), nullable=True))
        batch.add_column(
            sa.Column(
                "calibration_needed", sa.Boolean(), nullable=False, server_default=sa.false()
            )
        )
        batch.add_column(sa.Column("calibrated_w_c", sa.Float(), nullable=True))
        batch.add_column(sa.Column("calibrated_w_e", sa.Float(), nullable=True))
        batch.add_column(sa.Column("calibrated_w_d", sa.Float(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("buildings") as batch:
        for column in (
            "calibrated_w_d",
            "calibrated_w_e",
            "calibrated_w_c",
            "calibration_needed",
            "learned_until_ts",
        ):
            batch.drop_column(column)
