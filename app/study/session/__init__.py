"""The participant's session: the flow, its state, joining, checks and the turn."""
