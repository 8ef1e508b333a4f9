"""Dry runs: simulated participants with known reward dynamics through a study's real HTTP flow.

``client`` is the one client of the participant and admin APIs (any httpx-style client: a real
server or the app in-process), ``simulate`` drives simulated participants with it, ``report``
sums up r per query count, ``jobs`` stores the dry runs started from the API or the dashboard.
"""

# Simulated participants per dry run, in the API and the dashboard form alike (they used to
# drift: 1-50 in the form, 1-200 in the API). 50: a dry run runs in the serving process, on
# the cores real participants use, and 50 runs already show r per query with a usable spread.
DRY_RUN_SIZE = (1, 50)
