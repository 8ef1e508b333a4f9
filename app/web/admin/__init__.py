"""The researcher's side of the web app: the /admin pages, the admin API and their helpers."""
