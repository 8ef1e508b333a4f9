"""The study layer: database models, the participant state machine and its services."""
