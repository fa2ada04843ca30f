"""A measurement campaign: settings, routes, the adaptive loop, the store, the rig, the report.

``config`` (settings, the campaign TOML, the simulated truth, the demo), ``rig`` (the rig
description), ``routes`` (home pose, candidate pool, safe routes), ``backends`` (the
backends a rig names), ``loop`` (the adaptive loop), ``results`` (the stopping rule,
:class:`CampaignResult`), ``hardware_session`` (arming, confirmation and fault recovery on
a real rig), ``store`` (SQLite; on ``store_db``, with ``store_schema``, ``store_lock`` and
``export``), ``report`` (HTML).
"""
