"""The web layer: FastAPI app factory, participant API, pages and the server CLI."""
