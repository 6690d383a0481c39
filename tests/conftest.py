"""Shared pytest setup: a deterministic, database-less hypothesis profile for the property and fuzz tests."""

try:
    from hypothesis import HealthCheck, settings
except ImportError:  # hypothesis is in the test extra; without it only the property tests are skipped
    pass
else:
    # derandomize: the same examples on every run and machine; no example database on disk;
    # deadline None: the 2-core CI machine is shared, so per-example timing would be flaky
    settings.register_profile(
        "evland3d",
        derandomize=True,
        database=None,
        deadline=None,
        print_blob=True,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    )
    settings.load_profile("evland3d")
