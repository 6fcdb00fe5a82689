"""Pharos service: the online airspace coordination server (FastAPI, tick engine, stores, auth)."""
