"""The load generator of ``pharos bench service``: a lean RFC 6455 client (``client``) and the
driver that starts a real server and N WebSocket UAV clients on loopback (``service_bench``).
It talks to the service over the wire only."""
