"""Process wiring: one package per service (``services.<name>``), thin glue of library + transport.

Started by ``goalvlm serve <name>`` (see ``goalvlm.serve``) or ``python -m services.<name>`` from the
repository root.
"""
