"""admin: study status, participant config version and simulated flag"""

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"


def upgrade() -> None:
    with op.batch_alter_table("studies", schema=None) as batch_op:
        batch_op.add_column(
            sa.Column("status", sa.String(length=20), nullable=False, server_default="open")
        )
    op.execute("UPDATE studies SET status = 'closed' WHERE NOT is_open")
    with op.batch_alter_table("participants", schema=None) as batch_op:
        batch_op.add_column(sa.Column("config_version", sa.Integer(), nullable=True))
        batch_op.add_column(
            sa.Column("simulated", sa.Boolean(), nullable=False, server_default=sa.false())
        )
    op.execute(
        "UPDATE participants SET config_version = "
        "(SELECT config_version FROM studies WHERE studies.id = participants.study_id)"
    )


def downgrade() -> None:
    with op.batch_alter_table("participants", schema=None) as batch_op:
        batch_op.drop_column("simulated")
        batch_op.drop_column("config_version")
    with op.batch_alter_table("studies", schema=None) as batch_op:
        batch_op.drop_column("status")
