"""participants: the queries the learning phase ended with and the stopping rule's reason
(issue 29)"""

import sqlalchemy as sa
from alembic import op

revision = "0009"
down_revision = "0008"


def upgrade() -> None:
    with op.batch_alter_table("participants", schema=None) as batch_op:
        batch_op.add_column(sa.Column("learning_queries", sa.Integer(), nullable=True))
        batch_op.add_column(sa.Column("learning_stop", sa.String(length=20), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("participants", schema=None) as batch_op:
        batch_op.drop_column("learning_stop")
        batch_op.drop_column("learning_queries")
