"""Worlds: what a task gives the rest of the app (``app.worlds.base``), and which exist
(``app.worlds.registry``). See docs/worlds.md."""
