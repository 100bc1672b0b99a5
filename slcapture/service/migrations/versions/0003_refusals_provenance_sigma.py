"""refused attempts, calibration activations by serial, verifications; stations' size range
and sigma_share (issue 12)

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-20 01:02:08.258313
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
        "attempts",
        sa.Column("id", sa.String(length=40), nullable=False),
        sa.Column("station_id", sa.String(length=80), nullable=True),
        sa.Column("code", sa.String(length=40), nullable=False),
        sa.Column("message", sa.Text(), nullable=False),
        sa.Column("details", sa.JSON(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint("id"),
    )
    with op.batch_alter_table("attempts", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_attempts_created_at"), ["created_at"], unique=False)
        batch_op.create_index(batch_op.f("ix_attempts_station_id"), ["station_id"], unique=False)

    op.create_table(
        "verifications",
        sa.Column("id", sa.String(length=40), nullable=False),
        sa.Column("station_id", sa.String(length=80), nullable=False),
        sa.Column("division_m", sa.Float(), nullable=True),
        sa.Column("result", sa.JSON(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint("id"),
    )
    with op.batch_alter_table("verifications", schema=None) as batch_op:
        batch_op.create_index(
            batch_op.f("ix_verifications_created_at"), ["created_at"], unique=False
        )
        batch_op.create_index(
            batch_op.f("ix_verifications_station_id"), ["station_id"], unique=False
        )

    op.create_table(
        "calibration_activations",
        sa.Column("id", sa.String(length=40), nullable=False),
        sa.Column("device_serial", sa.String(length=200), nullable=False),
        sa.Column("device_id", sa.String(length=80), nullable=False),
        sa.Column("calibration_id", sa.String(length=40), nullable=False),
        sa.Column("forced", sa.Text(), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["calibration_id"],
            ["calibrations.id"],
        ),
        sa.PrimaryKeyConstraint("id"),
    )
    with op.batch_alter_table("calibration_activations", schema=None) as batch_op:
        batch_op.create_index(
            batch_op.f("ix_calibration_activations_created_at"), ["created_at"], unique=False
        )
        batch_op.create_index(
            batch_op.f("ix_calibration_activations_device_serial"), ["device_serial"], unique=False
        )

    with op.batch_alter_table("stations", schema=None) as batch_op:
        batch_op.add_column(sa.Column("min_size_m", sa.Float(), nullable=True))
        batch_op.add_column(sa.Column("max_size_m", sa.Float(), nullable=True))
        batch_op.add_column(sa.Column("sigma_share", sa.Float(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("stations", schema=None) as batch_op:
        batch_op.drop_column("sigma_share")
        batch_op.drop_column("max_size_m")
        batch_op.drop_column("min_size_m")

    with op.batch_alter_table("calibration_activations", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_calibration_activations_device_serial"))
        batch_op.drop_index(batch_op.f("ix_calibration_activations_created_at"))

    op.drop_table("calibration_activations")
    with op.batch_alter_table("verifications", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_verifications_station_id"))
        batch_op.drop_index(batch_op.f("ix_verifications_created_at"))

    op.drop_table("verifications")
    with op.batch_alter_table("attempts", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_attempts_station_id"))
        batch_op.drop_index(batch_op.f("ix_attempts_created_at"))

    op.drop_table("attempts")
