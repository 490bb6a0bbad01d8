"""The paper's tables from run records (never trains).

- ``kinds``: the registry of table kinds (``register_table_kind``, ``table_kinds``), ``build_tables``
  and the ``tables`` command; plugins add kinds (``tapd.tables``: ablation, combination, backfill).
- The built-in kinds: ``compare``, ``fixed_length``, ``plugplay``, ``efficiency`` (with the
  efficiency records it reads).
- Shared by the kinds: ``groups`` (records → seed groups, one config per row), ``rows`` (rows ×
  length columns, ranking and finishing a table), ``significance`` (the lead tests: † not significant,
  ° untested, Holm within a table), ``footnotes``.
- ``model`` (the format-independent table), ``render`` (md / tex / csv), ``output`` (files and the
  README index), ``reference`` (the paper's published numbers).
"""
