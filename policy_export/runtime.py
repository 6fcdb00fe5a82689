"""Moved to ``airspace.policy``; kept until ``service.engine`` and ``service.runtime`` import it there."""

from airspace.policy import Policy, load_policy  # noqa: F401
