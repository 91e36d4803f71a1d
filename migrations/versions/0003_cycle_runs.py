"""The hourly cycle: runs per (building, hour), rejection run, calibration state.

Revision ID: 0003
Revises: 0002
Create Date: 2024-01-03
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "cycle_runs",
        sa.Column("building_id", sa.String(64), nullable=False),
        sa.Column("hour_ts", sa.BigInteger(), nullable=False),
        sa.Column("started_ts", sa.BigInteger(), nullable=False),
        sa.Column("finished_ts", sa.BigInteger(), nullable=False),
        sa.Column("source", sa.String(16), nullable=False),
        sa.Column("reason", sa.String(500), nullable=False),
        sa.Column("param_version", sa.Integer(), nullable=True),
        sa.Column("phases", sa.JSON(), nullable=False),
        sa.Column("learning", sa.JSON(), nullable=True),
        sa.ForeignKeyConstraint(
            ["building_id"],
            ["buildings.id"],
            name="fk_cycle_runs_building_id_buildings",
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("building_id", "hour_ts", name="pk_cycle_runs"),
    )
    with op.batch_alter_table("buildings") as batch:
        batch.add_column(
            sa.Column("online_rejections", sa.Integer(), nullable=False, server_default="0")
        )
    with op.batch_alter_table("param_versions") as batch:
        batch.add_column(sa.Column("learned_until_ts", sa.BigInteger(), nullable=True))
        batch.add_column(sa.Column("calibration_state", sa.JSON(), nullable=True))
    with op.batch_alter_table("plans") as batch:
        batch.add_column(sa.Column("forecast_sources", sa.JSON(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("plans") as batch:
        batch.drop_column("forecast_sources")
    with op.batch_alter_table("param_versions") as batch:
        batch.drop_column("calibration_state")
        batch.drop_column("learned_until_ts")
    with op.batch_alter_table("buildings") as batch:
        batch.drop_column("online_rejections")
    op.drop_table("cycle_runs")
