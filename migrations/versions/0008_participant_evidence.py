"""participant_evidence: each participant's model evidence and its alternatives (issue 29)"""

import sqlalchemy as sa
from alembic import op

revision = "0008"
down_revision = "0007"


def upgrade() -> None:
    op.create_table(
        "participant_evidence",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("participant_id", sa.String(length=36), nullable=False),
        sa.Column("iteration", sa.Integer(), nullable=False),
        sa.Column("log_evidence", sa.Float(), nullable=False),
        sa.Column("log_evidence_one_mode", sa.Float(), nullable=False),
        sa.Column("log_evidence_no_switch", sa.Float(), nullable=False),
        sa.Column("source", sa.String(length=20), nullable=False),
        sa.Column("samples", sa.Integer(), nullable=False),
        sa.Column("seconds", sa.Float(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["participant_id"],
            ["participants.id"],
            name=op.f("fk_participant_evidence_participant_id_participants"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_participant_evidence")),
        sa.UniqueConstraint("participant_id", name=op.f("uq_participant_evidence_participant_id")),
    )


def downgrade() -> None:
    op.drop_table("participant_evidence")
