"""Initial schema: buildings, telemetry, hourly telemetry, forecasts, parameter versions,
plans, API keys, audit log.

Revision ID: 0001
Revises:
Create Date: 2024-01-01
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None

EPOCH = sa.BigInteger()


def _building_fk(table: str, *, nullable: bool = False) -> sa.Column:
    return sa.Column(
        "building_id",
        sa.String(64),
        sa.ForeignKey("buildings.id", ondelete="CASCADE", name=f"fk_{table}_building_id_buildings"),
        nullable=nullable,
    )


def upgrade() -> None:
    op.create_table(
        "buildings",
        sa.Column("id", sa.String(64), nullable=False),
        sa.Column("name", sa.String(200), nullable=False),
        sa.Column("timezone", sa.String(64), nullable=False),
        sa.Column("p_hp_max_kw", sa.Float(), nullable=False),
        sa.Column("p_bh_max_kw", sa.Float(), nullable=False),
        sa.Column("comfort_schedule_c", sa.JSON(), nullable=False),
        sa.Column("calibration_mode", sa.String(16), nullable=False),
        sa.Column("w_c", sa.Float(), nullable=False),
        sa.Column("w_e", sa.Float(), nullable=False),
        sa.Column("w_d", sa.Float(), nullable=False),
        sa.Column("latitude", sa.Float(), nullable=True),
        sa.Column("longitude", sa.Float(), nullable=True),
        sa.Column("forecast_provider", sa.String(32), nullable=True),
        sa.Column("created_ts", EPOCH, nullable=False),
        sa.Column("updated_ts", EPOCH, nullable=False),
        sa.PrimaryKeyConstraint("id", name="pk_buildings"),
    )
    op.create_table(
        "telemetry",
        _building_fk("telemetry"),
        sa.Column("ts", EPOCH, nullable=False),
        sa.Column("t_in_c", sa.Float(), nullable=False),
        sa.Column("t_out_c", sa.Float(), nullable=False),
        sa.Column("q_sol_wm2", sa.Float(), nullable=False),
        sa.Column("p_hp_kw", sa.Float(), nullable=False),
        sa.Column("p_bh_kw", sa.Float(), nullable=False),
        sa.Column("defrost", sa.Boolean(), nullable=False),
        sa.Column("received_ts", EPOCH, nullable=False),
        sa.PrimaryKeyConstraint("building_id", "ts", name="pk_telemetry"),
    )
    op.create_table(
        "telemetry_hourly",
        _building_fk("telemetry_hourly"),
        sa.Column("hour_ts", EPOCH, nullable=False),
        sa.Column("t_in_c", sa.Float(), nullable=True),
        sa.Column("t_out_c", sa.Float(), nullable=True),
        sa.Column("q_sol_wm2", sa.Float(), nullable=True),
        sa.Column("p_hp_kw", sa.Float(), nullable=True),
        sa.Column("p_bh_kw", sa.Float(), nullable=True),
        sa.Column("coverage", sa.Float(), nullable=False),
        sa.Column("n_samples", sa.Integer(), nullable=False),
        sa.Column("missing", sa.Boolean(), nullable=False),
        sa.Column("defrost", sa.Boolean(), nullable=False),
        sa.Column("computed_ts", EPOCH, nullable=False),
        sa.PrimaryKeyConstraint("building_id", "hour_ts", name="pk_telemetry_hourly"),
    )
    op.create_table(
        "forecasts",
        _building_fk("forecasts"),
        sa.Column("hour_ts", EPOCH, nullable=False),
        sa.Column("t_out_c", sa.Float(), nullable=False),
        sa.Column("q_sol_wm2", sa.Float(), nullable=False),
        sa.Column("issued_ts", EPOCH, nullable=False),
        sa.Column("provider", sa.String(32), nullable=False),
        sa.PrimaryKeyConstraint("building_id", "hour_ts", name="pk_forecasts"),
    )
    op.create_table(
        "param_versions",
        sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
        _building_fk("param_versions"),
        sa.Column("version", sa.Integer(), nullable=False),
        sa.Column("theta_state", sa.JSON(), nullable=False),
        sa.Column("theta_cost", sa.JSON(), nullable=True),
        sa.Column("losses", sa.JSON(), nullable=True),
        sa.Column("identifiability", sa.JSON(), nullable=True),
        sa.Column("reason", sa.String(200), nullable=False),
        sa.Column("created_ts", EPOCH, nullable=False),
        sa.PrimaryKeyConstraint("id", name="pk_param_versions"),
        sa.UniqueConstraint("building_id", "version", name="uq_param_versions_building_id"),
    )
    op.create_table(
        "plans",
        _building_fk("plans"),
        sa.Column("hour_ts", EPOCH, nullable=False),
        sa.Column("source", sa.String(16), nullable=False),
        sa.Column("setpoint_c", sa.Float(), nullable=False),
        sa.Column("p_hp_kw", sa.Float(), nullable=True),
        sa.Column("p_bh_kw", sa.Float(), nullable=True),
        sa.Column("steps", sa.JSON(), nullable=False),
        sa.Column("reason", sa.String(500), nullable=False),
        sa.Column("param_version", sa.Integer(), nullable=True),
        sa.Column("generated_ts", EPOCH, nullable=False),
        sa.PrimaryKeyConstraint("building_id", "hour_ts", name="pk_plans"),
    )
    op.create_table(
        "api_keys",
        sa.Column("id", sa.String(32), nullable=False),
        sa.Column("key_hash", sa.String(64), nullable=False),
        sa.Column("role", sa.String(16), nullable=False),
        _building_fk("api_keys", nullable=True),
        sa.Column("label", sa.String(200), nullable=True),
        sa.Column("created_ts", EPOCH, nullable=False),
        sa.Column("revoked_ts", EPOCH, nullable=True),
        sa.PrimaryKeyConstraint("id", name="pk_api_keys"),
    )
    op.create_table(
        "audit_log",
        sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
        _building_fk("audit_log"),
        sa.Column("actor", sa.String(64), nullable=False),
        sa.Column("setting", sa.String(64), nullable=False),
        sa.Column("old_value", sa.JSON(), nullable=True),
        sa.Column("new_value", sa.JSON(), nullable=True),
        sa.Column("at_ts", EPOCH, nullable=False),
        sa.PrimaryKeyConstraint("id", name="pk_audit_log"),
    )


def downgrade() -> None:
    for table in (
        "audit_log",
        "api_keys",
        "plans",
        "param_versions",
        "forecasts",
        "telemetry_hourly",
        "telemetry",
        "buildings",
    ):
        op.drop_table(table)
