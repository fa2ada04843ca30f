"""The measurement table: the data contract between measuring and inferring (pipeline stage 3).

``table`` (the long-format table, its sidecar TOML, reading, validation, writing) and
``examples/`` (shipped simulated tables).
"""
