"""study operations: pilot/preview participants, flags, config versions, exclusions, checks,
heartbeats and server errors (issue 12)
"""

import sqlalchemy as sa
from alembic import op

revision = "0006"
down_revision = "0005"


def upgrade() -> None:
    op.create_table(
        "server_errors",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("study_slug", sa.String(length=80), nullable=True),
        sa.Column("path", sa.String(length=500), nullable=False),
        sa.Column("status", sa.Integer(), nullable=False),
        sa.Column("detail", sa.Text(), nullable=False),
        sa.Column("at", sa.DateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_server_errors")),
    )
    with op.batch_alter_table("server_errors", schema=None) as batch_op:
        batch_op.create_index(
            batch_op.f("ix_server_errors_study_slug"), ["study_slug"], unique=False
        )

    op.create_table(
        "worker_heartbeats",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("server", sa.String(length=120), nullable=False),
        sa.Column("role", sa.String(length=20), nullable=False),
        sa.Column("alive_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("queue_length", sa.Integer(), nullable=False),
        sa.Column("last_item_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("detail", sa.JSON(), nullable=False),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_worker_heartbeats")),
        sa.UniqueConstraint("server", "role", name=op.f("uq_worker_heartbeats_server_role")),
    )
    op.create_table(
        "study_config_versions",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("study_id", sa.Integer(), nullable=False),
        sa.Column("version", sa.Integer(), nullable=False),
        sa.Column("config", sa.JSON(), nullable=False),
        sa.Column("changed", sa.JSON(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["study_id"],
            ["studies.id"],
            name=op.f("fk_study_config_versions_study_id_studies"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_study_config_versions")),
        sa.UniqueConstraint(
            "study_id", "version", name=op.f("uq_study_config_versions_study_id_version")
        ),
    )
    with op.batch_alter_table("study_config_versions", schema=None) as batch_op:
        batch_op.create_index(
            batch_op.f("ix_study_config_versions_study_id"), ["study_id"], unique=False
        )

    op.create_table(
        "check_answers",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("participant_id", sa.String(length=36), nullable=False),
        sa.Column("kind", sa.String(length=20), nullable=False),
        sa.Column("check_index", sa.Integer(), nullable=False),
        sa.Column("after_query", sa.Integer(), nullable=True),
        sa.Column("db_query", sa.Integer(), nullable=True),
        sa.Column("shown", sa.JSON(), nullable=False),
        sa.Column("expected", sa.String(length=40), nullable=False),
        sa.Column("answer", sa.String(length=40), nullable=True),
        sa.Column("passed", sa.Boolean(), nullable=True),
        sa.Column("rt_ms", sa.Integer(), nullable=True),
        sa.Column("events", sa.JSON(), nullable=True),
        sa.Column("shown_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("answered_at", sa.DateTime(timezone=True), nullable=True),
        sa.ForeignKeyConstraint(
            ["participant_id"],
            ["participants.id"],
            name=op.f("fk_check_answers_participant_id_participants"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_check_answers")),
        sa.UniqueConstraint(
            "participant_id",
            "kind",
            "check_index",
            name=op.f("uq_check_answers_participant_id_kind_check_index"),
        ),
    )
    with op.batch_alter_table("check_answers", schema=None) as batch_op:
        batch_op.create_index(
            batch_op.f("ix_check_answers_participant_id"), ["participant_id"], unique=False
        )

    op.create_table(
        "exclusions",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("study_id", sa.Integer(), nullable=False),
        sa.Column("participant_id", sa.String(length=36), nullable=False),
        sa.Column("rule", sa.String(length=40), nullable=False),
        sa.Column("reason", sa.Text(), nullable=False),
        sa.Column("created_by", sa.String(length=40), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["participant_id"],
            ["participants.id"],
            name=op.f("fk_exclusions_participant_id_participants"),
            ondelete="CASCADE",
        ),
        sa.ForeignKeyConstraint(
            ["study_id"],
            ["studies.id"],
            name=op.f("fk_exclusions_study_id_studies"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_exclusions")),
        sa.UniqueConstraint("participant_id", name=op.f("uq_exclusions_participant_id")),
    )
    with op.batch_alter_table("exclusions", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_exclusions_study_id"), ["study_id"], unique=False)

    with op.batch_alter_table("participants", schema=None) as batch_op:
        batch_op.add_column(
            sa.Column("pilot", sa.Boolean(), nullable=False, server_default=sa.false())
        )
        batch_op.add_column(
            sa.Column("preview", sa.Boolean(), nullable=False, server_default=sa.false())
        )
        batch_op.add_column(sa.Column("flags", sa.JSON(), nullable=False, server_default="[]"))
        batch_op.add_column(sa.Column("step_started_at", sa.DateTime(timezone=True), nullable=True))

    with op.batch_alter_table("rating_items", schema=None) as batch_op:
        batch_op.add_column(sa.Column("events", sa.JSON(), nullable=True))

    with op.batch_alter_table("practice_answers", schema=None) as batch_op:
        batch_op.add_column(sa.Column("events", sa.JSON(), nullable=True))

    # every existing study's current configuration is its first stored version
    studies = sa.table(
        "studies",
        sa.column("id", sa.Integer()),
        sa.column("config", sa.JSON()),
        sa.column("config_version", sa.Integer()),
        sa.column("created_at", sa.DateTime(timezone=True)),
    )
    versions = sa.table(
        "study_config_versions",
        sa.column("study_id", sa.Integer()),
        sa.column("version", sa.Integer()),
        sa.column("config", sa.JSON()),
        sa.column("changed", sa.JSON()),
        sa.column("created_at", sa.DateTime(timezone=True)),
    )
    conn = op.get_bind()
    rows = conn.execute(
        sa.select(studies.c.id, studies.c.config, studies.c.config_version, studies.c.created_at)
    ).all()
    if rows:
        op.bulk_insert(
            versions,
            [
                {
                    "study_id": r.id,
                    "version": r.config_version,
                    "config": r.config,
                    "changed": [],
                    "created_at": r.created_at,
                }
                for r in rows
            ],
        )


def downgrade() -> None:
    with op.batch_alter_table("practice_answers", schema=None) as batch_op:
        batch_op.drop_column("events")

    with op.batch_alter_table("rating_items", schema=None) as batch_op:
        batch_op.drop_column("events")

    with op.batch_alter_table("participants", schema=None) as batch_op:
        batch_op.drop_column("step_started_at")
        batch_op.drop_column("flags")
        batch_op.drop_column("preview")
        batch_op.drop_column("pilot")

    with op.batch_alter_table("exclusions", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_exclusions_study_id"))

    op.drop_table("exclusions")
    with op.batch_alter_table("check_answers", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_check_answers_participant_id"))

    op.drop_table("check_answers")
    with op.batch_alter_table("study_config_versions", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_study_config_versions_study_id"))

    op.drop_table("study_config_versions")
    op.drop_table("worker_heartbeats")
    with op.batch_alter_table("server_errors", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_server_errors_study_slug"))

    op.drop_table("server_errors")
