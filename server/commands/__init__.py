"""Subcommands that wire lower layers together (simulation to recording, hardware checks, policy trials).

They live here, above ``controller``, ``storage`` and ``policy``, so no lower layer imports ``server``.
"""
