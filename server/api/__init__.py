"""REST routers of the station server (mounted under ``/api`` by ``server.app``)."""
