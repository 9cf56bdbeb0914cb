"""The reliability scenarios (issue 12): faults, bad input, the soak. Each function drives the
running system and returns a :class:`testbed.results.Result`; tests/system/test_reliability_*.py
assert them at CI size, benchmarks/reliability/ writes their figures at full size."""
