"""selection rank: the chosen query's place by score (first queries drawn from a pool)"""

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"


def upgrade() -> None:
    with op.batch_alter_table("query_selections", schema=None) as batch_op:
        batch_op.add_column(sa.Column("rank", sa.Integer(), nullable=True))
    # every selection stored so far chose the best query (or a random one)
    op.execute("UPDATE query_selections SET rank = 0 WHERE acquisition <> 'random'")


def downgrade() -> None:
    with op.batch_alter_table("query_selections", schema=None) as batch_op:
        batch_op.drop_column("rank")
