"""The measurement table: the data contract between measuring and inferring (pipeline stage 3).

``table`` (the long-format table: :class:`Dataset`, reading, writing, building one in
code), ``sidecar`` (its sidecar TOML, :class:`Meta`), ``schema`` (the columns and the
validation of a frame) and ``examples/`` (shipped simulated tables).
"""
