"""Home settings: equipment limits and comfort band, holds, away periods, hourly prices.

Revision ID: 0004
Revises: 0003
Create Date: 2024-01-04
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None


def _fk(table: str) -> sa.ForeignKeyConstraint:
    return sa.ForeignKeyConstraint(
        ["building_id"], ["buildings.id"], name=f"fk_{table}_building_id_buildings",
        ondelete="CASCADE",
    )  # fmt: skip


def upgrade() -> None:
    with op.batch_alter_table("buildings") as batch:
        batch.add_column(sa.Column("power_cap_kw", sa.Float(), nullable=True))
        batch.add_column(sa.Column("bh_lockout_above_c", sa.Float(), nullable=True))
        batch.add_column(sa.Column("hp_lockout_below_c", sa.Float(), nullable=True))
        batch.add_column(sa.Column("hp_min_kw", sa.Float(), nullable=True))
        batch.add_column(
            sa.Column("comfort_band_c", sa.Float(), nullable=False, server_default="0")
        )
    op.create_table(
        "holds",
        sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
        sa.Column("building_id", sa.String(64), nullable=False),
        sa.Column("setpoint_c", sa.Float(), nullable=False),
        sa.Column("start_ts", sa.BigInteger(), nullable=False),
        sa.Column("end_ts", sa.BigInteger(), nullable=False),
        sa.Column("ended_ts", sa.BigInteger(), nullable=True),
        sa.Column("created_by", sa.String(64), nullable=False),
        _fk("holds"),
        sa.PrimaryKeyConstraint("id", name="pk_holds"),
    )
    op.create_table(
        "away_periods",
        sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
        sa.Column("building_id", sa.String(64), nullable=False),
        sa.Column("setpoint_c", sa.Float(), nullable=False),
        sa.Column("start_ts", sa.BigInteger(), nullable=False),
        sa.Column("end_ts", sa.BigInteger(), nullable=False),
        sa.Column("cancelled_ts", sa.BigInteger(), nullable=True),
        sa.Column("created_by", sa.String(64), nullable=False),
        sa.Column("created_ts", sa.BigInteger(), nullable=False),
        _fk("away_periods"),
        sa.PrimaryKeyConstraint("id", name="pk_away_periods"),
    )
    op.create_table(
        "energy_prices",
        sa.Column("building_id", sa.String(64), nullable=False),
        sa.Column("hour_ts", sa.BigInteger(), nullable=False),
        sa.Column("usd_per_kwh", sa.Float(), nullable=False),
        sa.Column("received_ts", sa.BigInteger(), nullable=False),
        _fk("energy_prices"),
        sa.PrimaryKeyConstraint("building_id", "hour_ts", name="pk_energy_prices"),
    )


def downgrade() -> None:
    op.drop_table("energy_prices")
    op.drop_table("away_periods")
    op.drop_table("holds")
    with op.batch_alter_table("buildings") as batch:
        for name in ("comfort_band_c", "hp_min_kw", "hp_lockout_below_c", "bh_lockout_above_c",
                     "power_cap_kw"):  # fmt: skip
            batch.drop_column(name)
