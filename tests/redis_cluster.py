"""A throwaway local Redis Cluster for tests (3 masters, no persistence, stopped by their PIDs).

Test modules take the session fixture with ``from redis_cluster import redis_cluster  # noqa: F401``
(and ``redis_cluster_url`` with it, for a test that needs only the URL).
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from loadgen.redis_cluster import LocalCluster, local_cluster


@pytest.fixture(scope="session")
def redis_cluster() -> Iterator[LocalCluster]:
    """A local Redis Cluster of 3 masters, one per test session (per xdist worker)."""
    with local_cluster(3) as cluster:
        yield cluster


@pytest.fixture(scope="session")
def redis_cluster_url(redis_cluster: LocalCluster) -> str:
    """A startup node's URL of the session's cluster (``RedisCluster.from_url`` finds the others)."""
    return redis_cluster.url
